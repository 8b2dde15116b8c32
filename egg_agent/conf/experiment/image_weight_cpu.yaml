# @package _global_
# dagger_cpu's MTRNN stage (const_attention_high_cpu with the sensors clipped to the demos' range) with the
# image features' squared errors in Eq. 11 weighted 0.1 against 1 for joints, torque and touch
# (train.loss_weights; eipl's weighting, not in the paper), so 50 image dims do not outweigh 7 joints.
# Reuse a paper_cpu run's demos and CAEs: data.paths=[<paper_cpu demo set>] train.cae_from=<paper_cpu train run>.
defaults:
  - /budget: cpu
  - override /attention: constant
  - override /feedback: high
name: image_weight_cpu
data:
  out_of_range: clip
train:
  loss_weights:
    image: 0.1
