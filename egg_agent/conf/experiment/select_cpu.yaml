# @package _global_
# dagger_cpu's MTRNN stage (const_attention_high_cpu with the sensors clipped to the demos' range) with
# rollout-based checkpoint selection over the MTRNN epochs (train.select; robomimic's practice, not in the
# paper; issue 18): every 2,500 epochs the policy runs closed loop on the validation seeds (2,000,000 +
# 1000 * seed + trial: 2 trials x the 8 trained conditions = 16 episodes, never the test seeds); the best
# is checkpoints/best.pt, which evaluate uses (final.pt stays: eval.checkpoint_choice=final).
# Reuse a paper_cpu run's demos and CAEs: data.paths=[<paper_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: select_cpu
data:
  out_of_range: clip
train:
  select:
    every: 2500
    trials: 2
    workers: 2
    stages: [policy]
