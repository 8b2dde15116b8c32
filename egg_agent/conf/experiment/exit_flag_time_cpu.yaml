# @package _global_
# exit_flag_cpu with the elapsed time as one more input of the exit detector (model.exit_detector_time; not in
# the paper; issue 18): p[t] = sigmoid(w . f[t] + c t + b), fitted on the demos' frames only (no relabelling).
# Cooking only advances with time: t tells a done egg from a nearly done one that the CAE features show alike.
# Apply it to a finished exit_flag_cpu run with train.resume=<that run>: the detector (of another form than the
# checkpoint's) is fitted on the demos; nothing else is trained again.
defaults:
  - exit_flag_cpu
name: exit_flag_time_cpu
model:
  exit_detector_time: true
