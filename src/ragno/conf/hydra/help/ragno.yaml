# `ragno <command> --help`: the command's config groups, then its resolved-free config.
app_name: ragno ${hydra.job.name}
header: |-
  ${hydra.help.app_name}: options are Hydra overrides (group=choice, key=value).
footer: |-
  Hydra flags work too: --cfg job (print the composed config), --hydra-help, -m (multirun).
template: |-
  ${hydra.help.header}

  == Config groups (group=choice) ==
  $APP_CONFIG_GROUPS

  == Config (override any key: key=value) ==
  $CONFIG

  ${hydra.help.footer}
