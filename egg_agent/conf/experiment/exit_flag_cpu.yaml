# @package _global_
# dagger_cpu's MTRNN stage (const_attention_high_cpu with the sensors clipped to the demos' range; the recipe
# of select_cpu_final) with the exit flag (model.exit_flag; not in the paper; issue 18): T[t] gains e[t],
# "the egg is done, go home", set in training from the expert's way home and at deployment by the exit
# detector, a logistic regression on the frame's CAE features fitted on the demos' last 10 frames before
# their way home (train.exit_lead_steps), latched after 3 consecutive frames above p = 0.5.
# Reuse a paper_cpu run's demos and CAEs: data.paths=[<paper_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: exit_flag_cpu
data:
  out_of_range: clip
model:
  exit_flag: true
