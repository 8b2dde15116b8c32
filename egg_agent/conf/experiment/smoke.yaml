# @package _global_
# Seconds: the MTRNN on the real log's sensors + the paper's CAE features, a few epochs (used by tests).
name: smoke
data:
  paths: ["${egg.shared:real_logs/train_normal_4_1}"]
train:
  stages: [cae, features, mtrnn]
  cae_epochs: 1
  mtrnn_epochs: 4
  checkpoint_every: 2
  log_every: 1
  progress: false
