# @package _global_
# The paper's data design (4 training mixtures x 2 heats x 4 demos = 32), model sizes (Table I/II: CAE
# 3 conv 8/16/32, FC 1000, MID 20/30; Cf 30 tau 5, Cs 7 tau 32) and feedback rates (0.8 motor, 0.6 others),
# with the epochs cut so that collect + train fit in about 90 min on a 2-core CPU (paper: 1,500 CAE and
# 20,000 MTRNN epochs, see `paper`). Measured here on the 32 demos (11,333 frames at 128 px): a CAE
# epoch on 1/8 of the frames takes 34 s (so a full pass ~4.5 min), an MTRNN epoch 0.09 s. With each CAE
# epoch on a random 1/4 of the frames the estimate was collect ~8 min + CAE ~45 min + MTRNN ~15 min; the
# full run measured collect 15.7 min + train 87.4 min (CAE 67, features 4, MTRNN 16) = 103 min (README).
name: paper_cpu
model:
  attention: true
  feedback: {motor: 0.8, torque: 0.6, tactile: 0.6, image: 0.6}
collect:
  # the quickstart's imitable demos (consistent start, regular rose strokes, see quickstart.yaml); with
  # reach_margin 0.05 this expert succeeded 20/20 on all 10 mixtures x 2 heats (one trial each)
  expert: {approach_angle_deg: [-130, -105], rim_direction: 1, rim_circles: [1, 1], stroke_pattern: rose,
           stir_height: 0.008, reach_margin: 0.05}
  ingredients: [plain, seaweed, corn, sausage]
  heats: [180, 190]
  trials: 4
  workers: 2
train:
  cae_epochs: 40
  cae_frame_stride: 4
  mtrnn_epochs: 10000
  checkpoint_every: 1000
  log_every: 50
  cae_checkpoint_every: 5
  cae_log_every: 1
eval:
  ingredients: [plain, seaweed, corn, sausage, soy_sauce, red_food_colouring, bamboo_shoots, cheese, minced_meat, spinach]
  heats: [180, 190]
  trials: 5
  workers: 2
