# @package _global_
# dart_cpu (the clipped MTRNN stage on demos with recoveries) with every demo held at its end for 20 more
# steps (train.end_hold_steps; not in the paper): dart_cpu's policies cook the egg but 28 of 40 episodes of
# one seed end at the time limit after passing within 0.08-0.24 rad of home without settling there (the
# demos end 5 steps after reaching home). Measured: 2% +- 2 against dart_cpu's 13% +- 10, the arm no better
# at settling (docs/results.md). Same demo set and CAEs as dart_cpu:
# data.paths=[<dart_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: dart_hold_cpu
data:
  out_of_range: clip
collect:
  command_noise: 0.02
train:
  end_hold_steps: 20
