# @package _global_
# The paper's ablation (Sec. "Analysis of arm trajectory"): no attention gate (A = 1).
defaults:
  - /budget: paper
  - override /attention: none
name: no_attention
