# @package _global_
# The best CPU variant (const_attention_high_cpu: a constant gate A = 0.5037, high feedback rates) with
# DAgger after its MTRNN stage (not in the paper): 3 rounds of 8 rollouts (1 per trained condition) of the
# current policy relabelled by the scripted expert (beta 0.5, 0.25, 0), each followed by 2,000 MTRNN
# epochs on the 32 demos + every round so far. checkpoints/round_<k>.pt is the policy that rolled out
# round k (round_0: the MTRNN stage's, i.e. const_attention_high_cpu itself). The sensors are read clipped
# to the demos' range, in training and at deployment (data.out_of_range=clip): the rounds hold the policy's
# own states, with torque and touch up to ~80x the demos' range, and without the clip one seed's loss went
# from 0.04 to 0.60 at its first round (docs/results.md). Reuse a paper_cpu run's demos and CAEs:
# data.paths=[<paper_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: dagger_cpu
data:
  out_of_range: clip
train:
  stages: [cae, features, mtrnn, dagger]
  dagger:
    rounds: 3
    beta: [0.5, 0.25, 0.0]
    trials: 1
    epochs: 2000
    workers: 2
