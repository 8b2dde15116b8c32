# @package _global_
# The attention ablation at paper_cpu's budget (same demos: start from its CAEs, train.cae_from=<paper_cpu run>).
defaults:
  - /budget: cpu
  - override /attention: none
name: no_attention_cpu
