# @package _global_
# exit_flag_cpu with the exit detector refitted on the trained policy's own frames (train.exit_relabel; not
# in the paper; issue 18): 2 closed-loop episodes per training condition on validation seeds, each frame before
# the flag labelled by the sim's mean doneness >= 0.99, join the demos' frames. The MTRNN is exit_flag_cpu's:
# apply it to a finished exit_flag_cpu run with train.resume=<that run> (nothing else is trained again).
defaults:
  - exit_flag_cpu
name: exit_relabel_cpu
train:
  exit_relabel:
    trials: 2
