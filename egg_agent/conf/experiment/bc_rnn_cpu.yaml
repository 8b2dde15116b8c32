# @package _global_
# BC-RNN (robomimic; not in the paper) in place of the MTRNN at paper_cpu's data and budget: the same
# demos, CAEs (train.cae_from=<paper_cpu run>), input noise and evaluation; only the policy differs.
defaults:
  - /budget: cpu
  - override /policy: bc_rnn
name: bc_rnn_cpu
