# @package _global_
# Train the MTRNN on the paper's real robot log (sensors + the paper's own CAE features of both views:
# the full 68-dim input; where a log has images, the CAE stages train on them). Evaluate the closed-loop
# style next-step error on the held-out log (never trained or tuned on).
#
# One log of 529 steps is 1/32 of the paper's data, so the paper's schedule (whole episodes, Adam 1e-3,
# 20,000 epochs) is 20,000 gradient steps on one sequence: at 3,000 such epochs the model had not fitted
# the training log (worse than "hold" T[t+1] = T[t] on every sensor modality) and, trained on the whole
# log from its first step, its slow context learns the log's timeline, which the held-out log does not
# share. Instead: random 64-step slices (8 a batch: one step per epoch over about the whole log, each
# slice from a zero state), Adam 1e-2 with the gradient norm clipped at 1, 30,000 epochs (a few minutes
# on one CPU core); the loss has then levelled off and the model beats "hold" on every modality of the
# training log. Held-out sensor values outside the training log's range are clipped to it (the held-out
# log's tactile lies 47% outside it; see egg_agent/data/normalize.py); the notes say how many.
name: real_logs
data:
  paths: ["${egg.shared:real_logs/train_normal_4_1}"]
  eval_dirs: ["${egg.shared:real_logs/test_normal_4_1}"]
  slice_len: 64
  batch_episodes: 8
  out_of_range: clip
train:
  stages: [cae, features, mtrnn]
  cae_epochs: 300
  mtrnn_epochs: 30000
  lr: 0.01
  grad_clip: 1.0
  checkpoint_every: 5000
