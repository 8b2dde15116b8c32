# @package model.feedback
# Low feedback rates: trust the real inputs more than the model's own predictions.
motor: 0.4
torque: 0.2
tactile: 0.2
image: 0.2
