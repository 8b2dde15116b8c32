# @package _global_
# no_attention_high_cpu with a constant gate A = 0.5037 (the trained gate's mean) instead of 1.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: const_attention_high_cpu
