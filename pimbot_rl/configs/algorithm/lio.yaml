# LIO (Yang et al., 2020). Defaults come from the env preset's reference block.
name: lio
policy_hidden: ${env.reference.policy_hidden}
incentive_hidden: ${env.reference.incentive_hidden}
r_max: ${env.reference.r_max}
# β: plain-SGD policy step, also the lookahead step
lr_actor: ${env.reference.lr_actor}
# Adam on the incentive objective, and a separate Adam on the cost of giving
lr_incentive: ${env.reference.lr_incentive}
lr_cost: ${env.reference.lr_cost}
cost_coeff: ${env.reference.cost_coeff}
entropy_coeff: ${env.reference.entropy_coeff}
gamma: ${env.reference.gamma}
epsilon_start: ${env.reference.epsilon_start}
epsilon_end: ${env.reference.epsilon_end}
epsilon_div: ${env.reference.epsilon_div}
# false (the official PIMbot code): benign agents model every learner, the adversary included,
# as a normal LIO learner in their lookahead
lookahead_models_adversary: false
# one lookahead copy per giver (null: when N > 2)
separate_givers: null
# the incentive gradient through θ̂: first_order (per-agent gradient kernels, no second-order graph,
# faster) or create_graph (the double-backward reference); both give the same gradient
lookahead_mode: first_order
