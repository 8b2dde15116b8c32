# @package _global_
# dagger_cpu's MTRNN stage (const_attention_high_cpu with the sensors clipped to the demos' range) with the
# predictions made during the expert's way home weighted 10 against 1 in Eq. 11 (train.phase_weights; not in
# the paper; issue 18): a demo's exit is ~10 of its ~340 steps, and the probe (`probe`) finds the egg's
# doneness in the features the policy reads, while its exits do not follow it.
# Reuse a paper_cpu run's demos and CAEs: data.paths=[<paper_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: exit_weight_cpu
data:
  out_of_range: clip
train:
  phase_weights:
    return: 10.0
