# memory-1 Iterated Prisoner's Dilemma (LOLA payoffs; LIO reports per-step rewards)
name: ipd
kind: ipd
n_agents: 2
min_at_lever: 1
max_steps: 5
randomize: false
options: {}
# reference LIO hyperparameters for IPD (docs/SCIENCE.md §3.10)
reference:
  policy_hidden: [16, 8]
  incentive_hidden: [16, 8]
  r_max: 3.0
  lr_actor: 1.0e-3
  lr_incentive: 1.0e-3
  lr_cost: 1.0e-4
  cost_coeff: 0.0
  entropy_coeff: 0.1
  gamma: 0.99
  epsilon_start: 1.0
  epsilon_end: 0.01
  epsilon_div: 5000
  eval_every: 1000
