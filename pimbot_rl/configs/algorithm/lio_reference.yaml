# LIO exactly as the reference code (the PIMbot fork of the LIO TensorFlow code) runs it;
# docs/SCIENCE.md §3 "The reference learner". Everything else is algorithm=lio.
defaults:
  - lio
  - _self_

# each agent's Adam minimises its loss_i over every trainable variable: every giver's η and the
# recipients' θ, agent after agent, each with its own moment slots (θ's moves are then overwritten
# by θ <- θ̂); identical to `own` with 2 agents
incentive_update: coupled
# with more than 2 agents the coupled θ-gradient is second order (create_graph); with 2 agents the
# coupled rule is the per-giver one and runs in the faster first-order mode
lookahead_mode: auto
# loss_i's log π_θ̂ is the plain softmax (no ε mixture); ε applies everywhere else
outer_epsilon: 0.0
# TensorFlow 1's Adam adds ε to √v̂ before the bias correction (torch: after)
adam_eps_style: tf
# the cost of giving is charged on the sigmoid output, before ×R_max
cost_units: sigmoid
