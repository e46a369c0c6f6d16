# lightning.Trainer arguments (null = Lightning's default). Any other Trainer argument: +trainer.NAME=VALUE.
#   trainer.fast_dev_run=true   trainer.limit_train_batches=4   trainer.accelerator=gpu trainer.devices=8
accelerator: auto
strategy: auto
devices: 1
num_nodes: 1
precision: 32-true          # bf16-mixed / 16-mixed for autocast on GPUs
max_epochs: 100
min_epochs: null
max_steps: -1
max_time: null
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
val_check_interval: null
check_val_every_n_epoch: 1
num_sanity_val_steps: null
log_every_n_steps: 10
accumulate_grad_batches: 1
gradient_clip_val: null
gradient_clip_algorithm: null
deterministic: null
benchmark: null
fast_dev_run: false
overfit_batches: 0.0
sync_batchnorm: false
enable_progress_bar: null
enable_model_summary: null
reload_dataloaders_every_n_epochs: 0
detect_anomaly: false
profiler: null
