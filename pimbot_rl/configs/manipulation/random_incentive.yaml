# the adversary sends uniformly random incentives in [low, high] (high defaults to R_max)
name: random_incentive
low: 0.0
high: ${algorithm.r_max}
