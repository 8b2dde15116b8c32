# @package _global_
# BC-RNN (robomimic; not in the paper) with exit_relabel_cpu's remedies (issue 19: the closed-loop remedies
# applied alike): the sensors clipped to the demos' range, the exit flag in T[t] (model.exit_flag) and its
# detector refitted on the policy's own frames (train.exit_relabel); only the policy differs from
# exit_relabel_cpu. Reuse a paper_cpu run's demos and CAEs: data.paths=[<demo set>] train.cae_from=<CAE run>.
defaults:
  - exit_relabel_cpu
  - override /policy: bc_rnn
name: bc_rnn_exit_cpu
