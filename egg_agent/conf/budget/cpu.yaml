# @package _global_
# The paper's data design (4 training mixtures x 2 heats x 4 demos = 32) with the epochs cut so that
# collect + train fit a 2-core CPU (measured: docs/results.md, "paper_cpu"), imitable demos, and the
# evaluation on all 10 mixtures x 2 heats x 5 trials.
defaults:
  - /demos: imitable
collect:
  ingredients: [plain, seaweed, corn, sausage]
  heats: [180, 190]
  trials: 4
  workers: 2
train:
  cae_epochs: 30
  cae_frame_stride: 4
  mtrnn_epochs: 10000
  # noisy MTRNN inputs (clean targets), not in the paper
  input_noise: 0.05
  checkpoint_every: 1000
  log_every: 50
  cae_checkpoint_every: 5
  cae_log_every: 1
eval:
  ingredients: [plain, seaweed, corn, sausage, soy_sauce, red_food_colouring, bamboo_shoots, cheese, minced_meat, spinach]
  heats: [180, 190]
  trials: 5
  workers: 2
