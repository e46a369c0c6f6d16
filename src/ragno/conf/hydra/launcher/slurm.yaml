# ragno train -m hydra/launcher=slurm trainer.accelerator=gpu trainer.devices=8 trainer.num_nodes=2 trainer.strategy=ddp
#     hydra.launcher.partition=gpu hydra.launcher.timeout_min=720 model=cam_few,3d_all   (pip install ragno[cluster])
# Each job of the sweep is one SLURM job (an array of them) through hydra-submitit-launcher: trainer.num_nodes
# nodes with trainer.devices GPUs and as many tasks each, one task per GPU; Lightning sees SLURM as its cluster
# environment (ranks from SLURM_PROCID / SLURM_LOCALID / SLURM_NODEID), so DDP starts no processes of its own.
# A job preempted or near its time limit gets SIGUSR2 (signal_delay_s before the limit), is requeued by
# submitit (up to max_num_timeout times after time-outs) and continues from its run dir's checkpoints/last.ckpt
# (ragno.tasks.train.resolve_ckpt_path; add checkpoint_every_n_steps=N to lose at most N steps).
# Every key below is hydra.launcher.KEY=... on the command line; the rest of submitit's SLURM options
# (qos, account, constraint, gres, exclude, mem_per_gpu, additional_parameters, ...) are the plugin's.
defaults:
  - submitit_slurm

nodes: ${trainer.num_nodes}
gpus_per_node: ${trainer.devices}
tasks_per_node: ${trainer.devices}   # one process per GPU, as Lightning's SLURM environment expects
cpus_per_task: 8                     # DataLoader workers (data.loader.num_workers) + the training process
mem_gb: null
timeout_min: 240
partition: null
name: ragno-${hydra.job.name}-${preset}   # the SLURM job name: the command and the preset
signal_delay_s: 120
max_num_timeout: 3
setup: []                            # shell lines run before srun, e.g. ["module load cuda", "source venv/bin/activate"]
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
