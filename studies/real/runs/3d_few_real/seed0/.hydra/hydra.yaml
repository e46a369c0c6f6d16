hydra:
  run:
    dir: /work/main/studies/real/runs/3d_few_real/seed0
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ragno ${hydra.job.name}
    header: '${hydra.help.app_name}: options are Hydra overrides (group=choice, key=value).'
    footer: 'Hydra flags work too: --cfg job (print the composed config), --hydra-help,
      -m (multirun).'
    template: '${hydra.help.header}


      == Config groups (group=choice) ==

      $APP_CONFIG_GROUPS


      == Config (override any key: key=value) ==

      $CONFIG


      ${hydra.help.footer}'
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: RUN
  searchpath: []
  callbacks:
    sweep_summary:
      _target_: ragno.tasks.sweep.SweepSummary
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.run.dir=/work/main/studies/real/runs/3d_few_real/seed0
    - hydra.mode=RUN
    task:
    - data=nuscenes
    - data.root=/work/shared/data/nuscenes-0523
    - data.splits.train=[scene-0523:0-29]
    - data.splits.val=[scene-0523:30-39]
    - data.loader.num_workers=2
    - scale=cpu
    - trainer.check_val_every_n_epoch=4
    - trainer.max_epochs=24
    - model=3d_few
    - augment=global
    - sampling=gt
    - seed=0
    - ckpt_path=last
    - trainer.enable_progress_bar=false
  job:
    name: train
    chdir: false
    override_dirname: augment=global,ckpt_path=last,data.loader.num_workers=2,data.root=/work/shared/data/nuscenes-0523,data.splits.train=[scene-0523:0-29],data.splits.val=[scene-0523:30-39],data=nuscenes,model=3d_few,sampling=gt,scale=cpu,seed=0,trainer.check_val_every_n_epoch=4,trainer.enable_progress_bar=false,trainer.max_epochs=24
    id: ???
    num: ???
    config_name: train
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: ragno.conf
      schema: pkg
      provider: main
    - path: ragno_pointnet.conf
      schema: pkg
      provider: ragno-plugin-pointnet
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/studies/real/runs/3d_few_real/seed0
    choices:
      scale: cpu
      model: 3d_few
      search: null
      refine: none
      arch: rpn
      trainer: default
      merge: softmax
      fusion: none
      encoder: ndt
      backbone: none
      augment: global
      sampling: gt
      trim: layers
      voxel: paper
      data: nuscenes
      arch/scale@_global_: rpn_cpu
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: ragno
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
