# @package _global_
# The README's main job (`make demo`: collect -> train CAE + MTRNN -> evaluate -> report, egg_agent/pipeline.py),
# sized for <= 20 min on a 2-core CPU: 2 training mixtures x 2 heats x 2 demos of the default 120-particle
# egg (a 60-particle egg is a single layer that cooks, sticks and burns differently: the expert fails it),
# a 64 px camera, a short CAE (8 epochs, each on a random half of the frames) and MTRNN training (3,000
# epochs, noisy inputs), and 2 evaluation trials per condition.
# Same model design as the paper (attention MTRNN, Cf 30 / Cs 7, feedback 0.8 motor / 0.6 others).
name: quickstart
env:
  image_size: 64
data:
  image_size: 64
model:
  attention: true
  cae: {image_size: 64}
  feedback: {motor: 0.8, torque: 0.6, tactile: 0.6, image: 0.6}
collect:
  # demos a regression policy can imitate: a consistent start (the approach reaches the rim on the arm's
  # side, one counter-clockwise rim circle; which start a demo takes is not visible in the observations,
  # so varied starts average out and drove the blade onto the rim) and the regular rose stroke pattern
  # (the egg decides only when to go home), sweeping 8 mm above the floor and 4 cm inside the wall
  # (room for the policy's errors: a 3 mm sweep made it press into the floor, torque-limit)
  expert: {approach_angle_deg: [-130, -105], rim_direction: 1, rim_circles: [1, 1], stroke_pattern: rose,
           stir_height: 0.008, reach_margin: 0.04}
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
