# @package _global_
# select_cpu_final's recipe (const_attention_high_cpu with the sensors clipped to the demos' range, the
# last checkpoint) on three times the demos: the same 4 training mixtures x 2 heats with 12 trials each
# (96 demos, demo seeds 0-11; the paper's 32 are trials 0-3) -- not in the paper (issues 18/19: is the
# closed loop limited by the model or by the data?). The CAEs may be paper_cpu's (train.cae_from=<paper_cpu
# train run>: trained on the first 32 demos' frames); the MTRNN epochs are the same 10,000, each 3x the steps.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: demos96_cpu
collect:
  trials: 12
data:
  out_of_range: clip
