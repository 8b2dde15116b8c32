# @package _global_
# `make demo`'s size (<= 20 min on a 2-core CPU): 2 training mixtures x 2 heats x 2 demos of the default
# 120-particle egg (a 60-particle egg is a single layer that cooks, sticks and burns differently: the
# expert fails it), a 64 px camera, a short CAE (8 epochs, each on a random half of the frames) and MTRNN
# training (3,000 epochs, noisy inputs), 2 evaluation trials per condition.
defaults:
  - /demos: imitable
env:
  image_size: 64
collect:
  ingredients: [plain, corn]
  heats: [180, 190]
  trials: 2
  workers: 2
train:
  cae_epochs: 8
  cae_frame_stride: 2
  mtrnn_epochs: 3000
  input_noise: 0.05
  checkpoint_every: 500
  log_every: 50
  cae_log_every: 1
eval:
  ingredients: [plain, corn]
  heats: [180, 190]
  trials: 2
  workers: 2
