# @package _global_
# Ablation: high feedback rates (lean on the model's own predictions).
defaults:
  - paper
name: feedback_high
model:
  feedback: {motor: 0.95, torque: 0.9, tactile: 0.9, image: 0.9}
