# @package _global_
# The attention ablation at `feedback_high_cpu`'s rates (0.95 motor / 0.9 others): the CPU configuration
# that succeeds most often (README, "paper_cpu and its ablations") without the modality attention gate
# (A = 1 for every IO dimension). Same demos, sizes, epochs and evaluation; start from a `paper_cpu` run's
# CAEs: `train.cae_from=<paper_cpu run dir>`.
defaults:
  - feedback_high_cpu
name: no_attention_high_cpu
model:
  attention: false
