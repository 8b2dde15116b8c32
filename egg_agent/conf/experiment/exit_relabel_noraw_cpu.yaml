# @package _global_
# exit_relabel_cpu with the relabelling rule "no raw particle left in the pan" (train.exit_relabel.rule=no_raw;
# not in the paper; issue 18) in place of "mean doneness >= 0.99": the outcome's own raw test, the one the
# expert waits for before going home (a mean of 0.99 can leave one or two particles raw, a failure). Apply it
# to a finished exit_flag_cpu run with train.resume=<that run> (nothing else is trained again).
defaults:
  - exit_relabel_cpu
name: exit_relabel_noraw_cpu
train:
  exit_relabel:
    rule: no_raw
