# the adversary descends its own objective (flip_entropy: its entropy bonus too, as the official code)
name: reverse_policy
flip_entropy: true
