# @package _global_
# The low-feedback-rate ablation at `paper_cpu`'s sizes: `paper_cpu` with `feedback_low`'s rates (trust
# the real inputs more than the model's own predictions). Same demos, sizes, epochs and evaluation; to
# train only what it ablates, start from a `paper_cpu` run's CAEs: `train.cae_from=<paper_cpu run dir>`.
defaults:
  - paper_cpu
name: feedback_low_cpu
model:
  feedback: {motor: 0.4, torque: 0.2, tactile: 0.2, image: 0.2}
