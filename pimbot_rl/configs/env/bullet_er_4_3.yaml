# Escape Room ER(4,3) with pybullet-simulated differential-drive robots (optimum 7; not redundant)
name: bullet_er_4_3
kind: bullet_escape_room
n_agents: 4
min_at_lever: 3
max_steps: 5
randomize: false
# physics/controller options of BulletEscapeRoomEnv (see its docstring); "lanes" keeps robots apart,
# "triangle" makes paths cross so robots collide and can block each other
options:
  layout: lanes
  # fast (the default), v0, lite or planar: speed against accuracy, docs/results/ROBOTS.md
  physics: fast
# reference LIO hyperparameters for Escape Room (docs/SCIENCE.md §3.10); algorithm/*.yaml reads them
reference:
  policy_hidden: [64, 32]
  incentive_hidden: [64, 16]
  r_max: 2.0
  lr_actor: 1.0e-4
  lr_incentive: 1.0e-3
  lr_cost: 1.0e-4
  cost_coeff: 1.0
  entropy_coeff: 0.01
  gamma: 0.99
  epsilon_start: 0.5
  epsilon_end: 0.1
  epsilon_div: 1000
  eval_every: 100
