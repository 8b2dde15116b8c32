# @package _global_
# The paper's training budget: CAE 1,500 epochs, MTRNN 20,000 epochs (Adam lr 1e-3), 32 demos (the schema's
# collect defaults: 4 mixtures x 2 heats x 4 trials). Days on a CPU: meant for a GPU machine.
train:
  cae_epochs: 1500
  mtrnn_epochs: 20000
