# @package _global_
# Ablation (paper, Sec. "Analysis of arm trajectory"): the same model and training without the modality
# attention gate (A = 1 for every IO dimension).
defaults:
  - paper
name: no_attention
model:
  attention: false
