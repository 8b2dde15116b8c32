# @package _global_
# The gate's scale without its modulation: `no_attention_high_cpu` with A = 0.5037 on every IO dimension
# instead of 1. Eq. 4 (sigmoid of a softmax over the 68 IO dims) keeps A in (0.5, 0.73) and, in trained
# runs, at 0.5006-0.5225 with mean 0.5037 (about sigmoid(1/68); README, "What the attention gate does").
# Against `feedback_high_cpu` (the gate) and `no_attention_high_cpu` (A = 1) it tells whether the gate's
# effect comes from its near-constant scale or from its modulation. Same demos, sizes, epochs and
# evaluation; start from a `paper_cpu` run's CAEs: `train.cae_from=<paper_cpu run dir>`.
# Measured (README, run 6; 3 seeds on run 4's CAEs, 2 trials per condition): 15/48 on the trained
# mixtures and 30/72 on the untrained ones, against the gate's 3/48 and 8/72 and A = 1's 18/48 and 30/72.
# Over 5 seeds (trained mixtures): 29/80 (36% +- 19), against the gate's 12/80 and A = 1's 20/80.
defaults:
  - no_attention_high_cpu
name: const_attention_high_cpu
model:
  fixed_attention: 0.5037
