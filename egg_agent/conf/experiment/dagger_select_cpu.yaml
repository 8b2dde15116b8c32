# @package _global_
# dagger_cpu with rollout-based selection over its DAgger rounds (not in the paper; issue 18): round 0's policy
# (the MTRNN stage's) and the policy at the end of each round run closed loop on the validation seeds
# (2,000,000 + 1000 * seed + trial: 2 trials x the 8 trained conditions = 16 episodes each, never the test
# seeds); the best is checkpoints/best.pt, which evaluate uses. Candidates: exactly rounds 0..3 (every = the
# round's epochs, the MTRNN stage not checked). Reuse a paper_cpu run's demos and CAEs as for dagger_cpu.
defaults:
  - dagger_cpu
name: dagger_select_cpu
train:
  select:
    every: ${train.dagger.epochs}  # a check at the end of every round
    trials: 2
    workers: 2
    stages: [dagger]
