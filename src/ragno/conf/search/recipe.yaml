# @package _global_
# ragno train -m search=recipe [hydra.sweeper.n_trials=40] [model=3d_all data=...]      (pip install ragno[cluster])
# A search over the learning recipe (docs/results/learning.md's questions) with Optuna's TPE sampler, through
# hydra-optuna-sweeper: each trial is one `ragno train` with the sampled overrides, its objective the run's
# final validation metric `objective` (val/mAP), maximised. The sweep dir gets optimization_results.yaml (the
# sweeper's best_params / best_value) and summary.json with every trial and the best one's overrides and job
# dir, also printed. With hydra/launcher=submitit_local or slurm, hydra.sweeper.n_jobs trials run at once.
# Change a range on the command line: 'optim.lr=tag(log,interval(1e-4,3e-3))'; fix a parameter: net.width=32
# (a plain override takes it out of the search). One seed per trial: a difference under ~2 seed stds means nothing
# (docs/results/learning.md measures 1-3 mAP points at scale=cpu); rerun the best ones over seeds.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

hydra:
  sweeper:
    direction: maximize
    study_name: ragno_recipe
    storage: null          # in memory; an RDB URL (sqlite:///optuna.db) keeps the study across invocations
    n_trials: 20
    n_jobs: 1              # trials launched at a time (one per process with a submitit launcher)
    max_failure_rate: 0.5  # failed trials (failed.json in their dir) tolerated before the search stops
    sampler:
      seed: 0
    params:
      optim.lr: tag(log, interval(3e-4, 1e-2))
      optim.pct_start: interval(0.05, 0.4)
      optim.weight_decay: choice(0.0, 1.0e-4)
      trainer.gradient_clip_val: choice(5, 10, 35)
      targets.min_radius: range(1, 3)
      net.prior: choice(0.01, 0.1)
      net.width: choice(16, 32)
      label_crop: choice(true, false)
