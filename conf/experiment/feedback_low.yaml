# @package _global_
# Ablation: low feedback rates (trust the real inputs more than the model's own predictions).
defaults:
  - paper
name: feedback_low
model:
  feedback: {motor: 0.4, torque: 0.2, tactile: 0.2, image: 0.2}
