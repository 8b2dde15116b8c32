# @package _global_
# The paper's settings: 32 demos (4 mixtures x 2 heats x 4 trials), CAE 1,500 epochs, MTRNN 20,000
# epochs, Adam lr 1e-3, Cf 30 (tau 5), Cs 7 (tau 32), feedback 0.8 motor / 0.6 others. Days on a CPU:
# meant for a GPU machine; `paper_cpu` keeps the design with fewer epochs.
name: paper
train:
  cae_epochs: 1500
  mtrnn_epochs: 20000
model:
  attention: true
  feedback: {motor: 0.8, torque: 0.6, tactile: 0.6, image: 0.6}
