# SLURM through submitit (pip install 'pimbot-rl[sweeps]'), with defaults for pimbot_rl jobs: one
# process per job, 1 torch thread (threads=1), 10 vectorised seeds, about 0.5 GB of memory; a
# 25000-episode job of the paper grid takes 5-15 min on one core. Select it with hydra/launcher=slurm
# (reproduce --launcher submitit_slurm does) and name your partition:
#   pimbot-rl train -m hydra/launcher=slurm hydra.launcher.partition=cpu algorithm.lr_actor=1e-4,1e-3
# Every key of hydra/launcher=submitit_slurm can be overridden (qos, account, constraint, setup,
# additional_parameters, ...); see docs/SWEEPS.md.
defaults:
  - submitit_slurm
  - _self_

# null: the cluster's default partition; set hydra.launcher.partition=NAME for another one
# (a `???` here would be ignored: merging onto submitit's schema keeps its null)
partition: null
cpus_per_task: 2
tasks_per_node: 1
timeout_min: 120
mem_gb: 4
array_parallelism: 64
name: pimbot-rl
