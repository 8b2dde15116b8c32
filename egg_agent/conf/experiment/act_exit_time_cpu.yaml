# @package _global_
# ACT (Zhao et al. 2023; not in the paper) with exit_flag_time_cpu's remedies (issue 19: the closed-loop remedies
# applied alike): the sensors clipped to the demos' range, the exit flag in T[t] (model.exit_flag) set at deployment
# by the detector on the CAE features and the elapsed time (model.exit_detector_time), fitted on the demos; only the
# policy differs from exit_flag_time_cpu (and from bc_rnn_exit_time_cpu). Reuse a paper_cpu run's demos and CAEs:
# data.paths=[<demo set>] train.cae_from=<CAE run>.
defaults:
  - exit_flag_time_cpu
  - override /policy: act
name: act_exit_time_cpu
