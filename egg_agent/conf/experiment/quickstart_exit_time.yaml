# @package _global_
# The quickstart with the exit flag (model.exit_flag; not in the paper; issue 18) and its detector's time
# input (model.exit_detector_time): T[t] gains e[t], "the egg is done, go home", set in training from the
# expert's way home, at deployment by p[t] = sigmoid(w . f[t] + c t + b) fitted on the demos' frames.
# exit_flag_time_cpu's remedy at make demo's size.
defaults:
  - quickstart
name: quickstart_exit_time
model:
  exit_flag: true
  exit_detector_time: true
