# @package _global_
# The paper's settings: 32 demos, CAE 1,500 epochs, MTRNN 20,000 epochs, Adam lr 1e-3, Cf 30 (tau 5),
# Cs 7 (tau 32), the attention gate, feedback 0.8 motor / 0.6 others. For a GPU machine (see paper_cpu).
defaults:
  - /budget: paper
name: paper
