# @package _global_
# The attention ablation of feedback_high_cpu.
defaults:
  - /budget: cpu
  - override /attention: none
  - override /feedback: high
name: no_attention_high_cpu
