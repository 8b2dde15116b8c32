# @package _global_
# bc_rnn_exit_hold_cpu's recipe (not in the paper; issue 18) at make demo's size: the quickstart's demos, CAEs
# and evaluation, with BC-RNN as the policy, the sensors clipped to the demos' range, the exit flag in T[t]
# (model.exit_flag) set by the detector on the CAE features and the elapsed time (model.exit_detector_time),
# and every demo held at its last step 20 more steps (train.end_hold_steps).
defaults:
  - quickstart_exit_time
  - override /policy: bc_rnn
name: quickstart_bc_rnn_exit_hold
data:
  out_of_range: clip
train:
  end_hold_steps: 20
