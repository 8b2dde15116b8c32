# @package _global_
# exit_flag_time_cpu (the exit flag, its detector reading the CAE features and the elapsed time) with DAgger after
# its MTRNN stage (not in the paper; issue 18): dagger_cpu's rounds (3 rounds of 8 rollouts, 1 per trained condition,
# of the current policy relabelled by the scripted expert, beta 0.5, 0.25, 0; each followed by 2,000 MTRNN epochs on
# the 32 demos + every round so far). The flag fixes the exit; the rounds are for the strokes (the blocks that are
# exit_flag_time_cpu's main failure). The relabeller's phase gives the rounds' flag in T[t]; the detector stays the
# demo-fitted one. Apply it to a finished exit_flag_time_cpu run with train.resume=<that run> (the MTRNN stage is
# not trained again); checkpoints/round_<k>.pt is the policy that rolled out round k.
defaults:
  - exit_flag_time_cpu
name: dagger_exit_time_cpu
train:
  stages: [cae, features, mtrnn, dagger]
  dagger:
    rounds: 3
    beta: [0.5, 0.25, 0.0]
    trials: 1
    epochs: 2000
    workers: 2
