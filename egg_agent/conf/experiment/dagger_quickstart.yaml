# @package _global_
# The quickstart with DAgger (not in the paper): after the MTRNN stage, 3 rounds of 8 rollouts of the
# current policy relabelled by the scripted expert (beta 0.5, 0.25, 0), each followed by 1,000 MTRNN epochs
# on the demos + every round so far. Reuse a quickstart run's demos and CAEs:
# data.paths=[<quickstart demo set>] train.cae_from=<quickstart train run>.
defaults:
  - /budget: quickstart
name: dagger_quickstart
train:
  stages: [cae, features, mtrnn, dagger]
  dagger:
    rounds: 3
    beta: [0.5, 0.25, 0.0]
    trials: 2
    epochs: 1000
    workers: 2
