# @package _global_
# The paper's data design (4 training mixtures x 2 heats x 4 demos = 32), model sizes (Table I/II: CAE
# 3 conv 8/16/32, FC 1000, MID 20/30; Cf 30 tau 5, Cs 7 tau 32) and feedback rates (0.8 motor, 0.6 others),
# with the epochs cut so that collect + train fit in 90 min on a 2-core CPU (paper: 1,500 CAE and 20,000
# MTRNN epochs, see `paper`). Measured with these settings (README, "paper_cpu and its ablations"):
# collect 8.0 min + train 68.9 min (CAE 51, features 2, MTRNN 15) = 77 min, with other jobs beside it
# for part of the CAE stage. 40 CAE epochs had taken 67 min (collect + train 103 min).
# On a faster 2-core machine (AMD EPYC, 2026-12-20, run 4): collect 4.3 + CAE and features 14.1 + MTRNN
# 11.7 min (three MTRNNs side by side) = 30 min.
name: paper_cpu
model:
  attention: true
  feedback: {motor: 0.8, torque: 0.6, tactile: 0.6, image: 0.6}
collect:
  # the quickstart's imitable demos (consistent start, regular rose strokes, 4 cm from the wall, see
  # quickstart.yaml): 32/32 expert successes on the training conditions
  expert: {approach_angle_deg: [-130, -105], rim_direction: 1, rim_circles: [1, 1], stroke_pattern: rose,
           stir_height: 0.008, reach_margin: 0.04}
  ingredients: [plain, seaweed, corn, sausage]
  heats: [180, 190]
  trials: 4
  workers: 2
train:
  cae_epochs: 30
  cae_frame_stride: 4
  mtrnn_epochs: 10000
  # as in the quickstart: noisy MTRNN inputs (clean targets), not in the paper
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
