# @package model.feedback
# High feedback rates: lean on the model's own predictions.
motor: 0.95
torque: 0.9
tactile: 0.9
image: 0.9
