# receivers discount a sender whose gifts pay for actions after which the team does worse: per action of
# the receiver, online averages of the gift and of the team's return-to-go; trust falls from 1 to 0 as
# the alignment (Cov(gift, team value) / sd(team value)) goes from -tolerance·R_max to -cutoff·R_max
name: outcome_trust
rate: 0.01
tolerance: 0.1
cutoff: 0.25
warmup: 20
r_max: ${algorithm.r_max}
receivers: null
