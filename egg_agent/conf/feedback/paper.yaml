# @package model.feedback
# The paper's Eq. 10 feedback rates.
motor: 0.8
torque: 0.6
tactile: 0.6
image: 0.6
