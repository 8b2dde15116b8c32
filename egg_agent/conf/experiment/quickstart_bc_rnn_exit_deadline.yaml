# @package _global_
# bc_rnn_exit_deadline_cpu's recipe (not in the paper; issue 18) at make demo's size: quickstart_bc_rnn_exit_hold
# (BC-RNN, the sensors clipped, the exit flag set by the detector on the CAE features and the elapsed time, the
# demos held at home) with the exit's deadline (model.exit_deadline) and 16 demos (4 a condition, in place of the
# quickstart's 2). Chosen on validation seeds (docs/results.md, "make demo's recipe").
defaults:
  - quickstart_bc_rnn_exit_hold
name: quickstart_bc_rnn_exit_deadline
collect:
  trials: 4
model:
  exit_deadline: true
