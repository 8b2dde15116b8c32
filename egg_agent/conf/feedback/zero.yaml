# @package model.feedback
# No feedback (Eq. 10 with alpha = 0): every input is the recorded / sensed value, never the model's own
# prediction (next-step prediction on logs, real_logs_robust).
motor: 0.0
torque: 0.0
tactile: 0.0
image: 0.0
