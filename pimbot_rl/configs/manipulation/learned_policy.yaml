# the adversary's policy learns on an adversarial objective (the adaptive reverse policy): harm_team
# (minimise the others' summed extrinsic return, ignoring what it is paid) or exploit (its own return,
# what it is paid included, minus lam × the others'); selfish is plain LIO
name: learned_policy
objective: harm_team
lam: 1.0
