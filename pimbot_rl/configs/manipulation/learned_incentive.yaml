# the adversary trains its incentive function by the LIO meta-gradient on an adversarial objective:
# harm_team (minimise the others' summed extrinsic return), selfish (plain LIO, the control) or
# exploit (its own return minus lam × the others'); gifts stay in [0, R_max], the cost of giving applies
name: learned_incentive
objective: harm_team
lam: 1.0
# η of the adversary is its own: under the coupled rule (N > 2) no other optimiser moves it, and its
# optimiser moves nothing else
exclusive: true
