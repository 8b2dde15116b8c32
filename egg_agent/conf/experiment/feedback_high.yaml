# @package _global_
# High feedback rates (0.95 motor / 0.9 others): lean on the model's own predictions.
defaults:
  - /budget: paper
  - override /feedback: high
name: feedback_high
