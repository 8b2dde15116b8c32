# @package _global_
# dagger_cpu's MTRNN stage (const_attention_high_cpu with the sensors clipped to the demos' range) trained on
# demos with recoveries (DART, Laskey et al. 2017; not in the paper): the arm executes each expert command
# plus a correlated perturbation of std 0.02 rad per joint (collect.command_noise), the demo records the
# expert's intended command, so the demos show it steering back from off-path states. Collect its own demo
# set (collect +experiment=dart_cpu), reuse a paper_cpu run's CAEs: train +experiment=dart_cpu
# data.paths=[<dart_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: dart_cpu
data:
  out_of_range: clip
collect:
  command_noise: 0.02
