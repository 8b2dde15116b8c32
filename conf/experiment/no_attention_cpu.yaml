# @package _global_
# The attention ablation at `paper_cpu`'s sizes: `paper_cpu` without the modality attention gate (A = 1
# for every IO dimension). Same demos (same `collect` config, so the sweep shares one demo set). To
# train only what it ablates, start from a `paper_cpu` run's CAEs: `train.cae_from=<paper_cpu run dir>`.
defaults:
  - paper_cpu
name: no_attention_cpu
model:
  attention: false
