# @package _global_
# Train the MTRNN on the paper's real robot log (sensors + the paper's own CAE features of both views:
# the full 68-dim input; where a log has images, the CAE stages train on them). Evaluate the closed-loop
# style next-step error on the held-out log (never trained or tuned on).
name: real_logs
data:
  paths: ["${egg.shared:real_logs/train_normal_4_1}"]
  eval_dirs: ["${egg.shared:real_logs/test_normal_4_1}"]
train:
  stages: [cae, features, mtrnn]
  cae_epochs: 300
  mtrnn_epochs: 3000
  checkpoint_every: 500
