# pimbot_rl training configuration (Hydra). Every key can be overridden on the command line:
#   pimbot-rl train env=er_2_1 algorithm=lio n_seeds=10 episodes=25000 run_dir=runs/er21
defaults:
  - env: er_2_1
  - algorithm: lio
  - manipulation: none
  - defence: none
  - _self_

# index of the manipulating agent (the others are benign LIO agents)
adversary: 0
# independent runs trained together as one batch dimension (vectorised seeds)
n_seeds: 1
# first seed; the run uses seed, seed+1, ..., seed+n_seeds-1 (or the explicit list `seeds`)
seed: 0
seeds: null
# training episodes per seed
episodes: 25000
# episodes per seed per LIO iteration (the reference uses 1)
episodes_per_iter: 1
# evaluate every this many episodes on n_eval episodes per seed (ER 100, IPD 1000)
eval_every: ${env.reference.eval_every}
n_eval: 10
# checkpoint every this many episodes and at the end
checkpoint_every: 5000
# where eval.csv, config.yaml, status.json and checkpoint.pt go. In a multirun (-m) this default
# is replaced by the job's own output dir ${hydra.sweep.dir}/${hydra.sweep.subdir}, so that jobs
# never share a directory; an explicit run_dir=... always wins (docs/SWEEPS.md)
run_dir: runs/${env.name}/${algorithm.name}-${manipulation.name}-${defence.name}/seed${seed}x${n_seeds}
# continue from run_dir/checkpoint.pt; without it an existing run_dir is never overwritten.
# Multirun jobs skip a complete run of the same config and resume an unfinished one by themselves
resume: false
# replace an existing run in run_dir (its files are deleted first)
overwrite: false
# TorchRL loggers: csv and/or wandb (always offline)
logger: [csv]
progress: true
# torch intra-op threads; 1 is fastest for these tiny networks
threads: 1
device: cpu
# robot rooms: record one evaluation episode as a video at the end
eval_video: false
# start from the trained weights of this run directory (same game, agents, networks and seeds;
# any env of the game, e.g. fine-tune an abstract-room policy with env=bullet_er_2_1)
init_from: null

hydra:
  run:
    dir: ${run_dir}
  sweep:
    # pass a fixed hydra.sweep.dir=... to re-launch a sweep (completed jobs are skipped)
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    # one directory per job named by its overrides (e.g. algorithm.lr_actor=0.001,seed=1): stable
    # when a sweep is re-launched with more values; hydra.sweep.subdir=${hydra.job.num} numbers them
    subdir: ${hydra.job.override_dirname}
  # Hydra's record of a job (.hydra/{config,hydra,overrides}.yaml) is written by the task once the
  # run directory accepted the run, not by Hydra before it (a refused command writes nothing into
  # an existing run): pimbot_rl.experiments.task.record_hydra_files
  output_subdir: null
  job_logging:
    handlers:
      file:
        # the job's log file (RUN_DIR/cli.log) is made at the first line logged, not at start-up
        delay: true
  job:
    chdir: false
    config:
      override_dirname:
        # the run-only fields (pimbot_rl.config.schema.RUN_ONLY_FIELDS: they do not change the
        # run) stay out of the directory names, and so does device, so that the directories do not
        # depend on the machine (a run on another device is still another run: it is not reused)
        exclude_keys: [run_dir, resume, overwrite, progress, threads, logger, device]
