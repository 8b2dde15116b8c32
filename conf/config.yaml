# Top-level config of every command (python -m egg_agent COMMAND [overrides]).
# The schema (types, defaults, docs) is egg_agent/config.py; the group files below only override it.
defaults:
  - egg_schema
  - env: default
  - model: default
  - data: default
  - train: default
  - _self_

seed: 0

hydra:
  job:
    name: ${command}
    chdir: false
  run:
    dir: outputs/${command}/${now:%Y-%m-%d_%H-%M-%S_%f}
  sweep:
    dir: outputs/multirun/${command}/${now:%Y-%m-%d_%H-%M-%S_%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
