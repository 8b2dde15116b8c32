# @package _global_
# The paper's data design, model sizes, gate and feedback rates at a 2-core CPU's budget.
defaults:
  - /budget: cpu
name: paper_cpu
