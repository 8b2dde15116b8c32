# @package _global_
# The high-feedback-rate ablation at `paper_cpu`'s sizes: `paper_cpu` with `feedback_high`'s rates (lean
# on the model's own predictions). Same demos, sizes, epochs and evaluation; to train only what it
# ablates, start from a `paper_cpu` run's CAEs: `train.cae_from=<paper_cpu run dir>`.
defaults:
  - paper_cpu
name: feedback_high_cpu
model:
  feedback: {motor: 0.95, torque: 0.9, tactile: 0.9, image: 0.9}
