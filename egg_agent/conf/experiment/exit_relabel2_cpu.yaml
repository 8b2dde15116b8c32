# @package _global_
# exit_relabel_cpu with two relabelling rounds (train.exit_relabel.rounds; not in the paper; issue 18): the
# second round runs the policy with the first round's detector deciding the exit, on validation seeds of its
# own, and refits on the demos' frames and both rounds' (DAgger's aggregation), so the frames where that
# detector went home too early become its negatives. Apply it to a finished exit_flag_cpu run with
# train.resume=<that run> (nothing else is trained again).
defaults:
  - exit_relabel_cpu
name: exit_relabel2_cpu
train:
  exit_relabel:
    rounds: 2
