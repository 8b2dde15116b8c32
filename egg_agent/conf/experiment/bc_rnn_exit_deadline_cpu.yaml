# @package _global_
# bc_rnn_exit_hold_cpu with a deadline for the exit (model.exit_deadline; not in the paper, issue 18): the flag is
# also set at the step the latest demo went home, whatever the detector reads, so an egg whose look the detector
# never learnt (red food colouring: 22 of the hold recipe's 27 untrained failures ended at the time limit with the
# egg done) still goes home. Only model.exit_deadline differs from bc_rnn_exit_hold_cpu; apply it to a finished
# bc_rnn_exit_hold_cpu run with train.resume=<that run> (the detector is fitted again with the deadline, nothing
# else is trained).
defaults:
  - bc_rnn_exit_hold_cpu
name: bc_rnn_exit_deadline_cpu
model:
  exit_deadline: true
