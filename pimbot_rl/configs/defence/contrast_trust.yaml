# receivers keep only the action-contingent part of each sender's incentives, gated by an online
# trust score (share of the sender's variance explained by the receiver's action); no R_max needed
name: contrast_trust
rate: 0.05
r_low: 0.02
r_high: 0.1
warmup: 20
receivers: null
