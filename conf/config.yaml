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
    config:
      override_dirname:
        # a sweep's job dirs are named by the overrides that vary, not by paths: a path's "/" would nest
        # the job dir (and a long one passes the 255-byte file-name limit); job.num keeps the names apart.
        # "-" and "_" instead of "=" and ",": a job dir is then a valid unquoted override value
        # (eval.checkpoint=<job dir>, train.cae_from=<job dir>)
        kv_sep: "-"
        item_sep: "_"
        exclude_keys: [command, data.paths, data.eval_dirs, data.cache_dir, train.cae_from, train.resume,
                       collect.out, collect.replay_from, eval.checkpoint, eval.demo_dataset, report.path,
                       report.out]
  run:
    dir: outputs/${command}/${now:%Y-%m-%d_%H-%M-%S_%f}
  sweep:
    dir: outputs/multirun/${command}/${now:%Y-%m-%d_%H-%M-%S_%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
