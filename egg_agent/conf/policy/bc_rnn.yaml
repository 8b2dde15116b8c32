# BC-RNN (robomimic): 2-layer LSTM, 400 units (torchrl's LSTMModule), sequences of 10, state reset every
# 10 steps in rollouts; deterministic head with an L2 loss (no GMM) (egg_agent/policy/bc_rnn.py).
name: bc_rnn
bc_rnn:
  hidden_size: 400
  num_layers: 2
  seq_len: 10
  loss: l2
  epochs: 300
  batch_size: 16
  lr: 1.0e-4
  weight_decay: 0.0
