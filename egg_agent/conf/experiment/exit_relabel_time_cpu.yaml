# @package _global_
# exit_relabel_cpu with the elapsed time as one more input of the exit detector (model.exit_detector_time;
# not in the paper; issue 18): p[t] = sigmoid(w . f[t] + c t + b). The relabelling rounds found the linear
# detector on the CAE features unable to tell a done egg from a nearly done one on the policy's own frames;
# cooking only advances with time. Apply it to a finished exit_flag_cpu run with train.resume=<that run>: the
# detector (of another form than the checkpoint's) is fitted on the demos, then relabelled as in exit_relabel_cpu.
defaults:
  - exit_relabel_cpu
name: exit_relabel_time_cpu
model:
  exit_detector_time: true
