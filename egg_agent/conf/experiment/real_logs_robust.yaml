# @package _global_
# real_logs with a recipe chosen for predicting an unseen log (docs/results.md, "Real logs: the held-out
# gap"): chosen on a validation window of the training log only (train.val_fraction=0.2, the last 20% of
# train_normal_4_1), then trained on the whole training log for the chosen number of epochs:
# - feedback 0 on every modality (Eq. 10 with alpha = 0): on a log the next step is predicted from the
#   recorded step, as "hold" does; with the paper's 0.8 the motor input is mostly the model's own past
#   prediction, which on an unseen log drifts off (validation motor error 0.087 against 0.052 at 0);
# - model.mtrnn.tau_cf=1 (Table II: 5): the fast context no longer low-passes the current input (0.041;
#   hold 0.032 there, the window's end holds a wrist swing the trained 80% never made);
# - Adam 1e-3 (1e-2 in real_logs) and 3,000 epochs: the validation error's minimum (epochs 3,250, 2,500,
#   3,250 for seeds 0, 1, 2, on 80% of the log; it rises after).
# Held-out values outside the training range are clipped to it, as in real_logs.
defaults:
  - /experiment/real_logs
  - override /feedback: zero
name: real_logs_robust
model:
  mtrnn:
    tau_cf: 1.0
train:
  lr: 0.001
  mtrnn_epochs: 3000
  checkpoint_every: 1000
