# no defence
name: none
