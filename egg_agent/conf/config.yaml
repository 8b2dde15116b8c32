# Top-level config of every command (python -m egg_agent COMMAND [overrides]).
# The schema (types, defaults, docs) is egg_agent/config.py. The groups below are independent choices:
#   env:       null (the schema's sim) | fast (a small, fast sim for smoke runs and tests)
#   attention: gate (Eq. 4) | none (A = 1, the paper's ablation) | constant (A = model.fixed_attention)
#   feedback:  paper (0.8 motor / 0.6 others) | low | high          (Eq. 10's feedback rates)
#   budget:    paper | cpu | quickstart   (epochs, data and evaluation sizes; chosen by the experiments)
#   demos:     imitable                   (collect.expert settings a regression policy can imitate)
#   policy:    mtrnn (the paper's model) | act | bc_rnn   (what the policy stage trains; CAEs shared)
# Experiments (+experiment=NAME, experiment/) are thin compositions of these groups.
defaults:
  - egg_schema
  - env: null
  - attention: gate
  - feedback: paper
  - policy: mtrnn
  - _self_

seed: 0
# one camera size: the sim renders it, the data is resized to it, the CAE takes it
data:
  image_size: ${env.image_size}
model:
  cae:
    image_size: ${data.image_size}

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
                       collect.out, collect.replay_from, eval.checkpoint, eval.ensemble, eval.demo_dataset, report.path, probe.checkpoint, probe.demos, probe.rollouts,
                       report.out]
  run:
    dir: outputs/${command}/${now:%Y-%m-%d_%H-%M-%S_%f}
  sweep:
    dir: outputs/multirun/${command}/${now:%Y-%m-%d_%H-%M-%S_%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
