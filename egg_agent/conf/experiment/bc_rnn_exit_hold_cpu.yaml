# @package _global_
# bc_rnn_exit_time_cpu with every demo extended by 20 held home steps (train.end_hold_steps; not in the paper):
# BC-RNN's episodes that end at the time limit have the flag set and the arm parked with the wrist pitch ~0.1 rad
# short of home (its command too), because a demo holds home for 5 of its ~340 steps, half a BC-RNN sequence;
# 20 held steps are two whole sequences at home with the flag set. Only train.end_hold_steps differs from
# bc_rnn_exit_time_cpu. Reuse a paper_cpu run's demos and CAEs: data.paths=[<demo set>] train.cae_from=<CAE run>.
defaults:
  - bc_rnn_exit_time_cpu
name: bc_rnn_exit_hold_cpu
train:
  end_hold_steps: 20
