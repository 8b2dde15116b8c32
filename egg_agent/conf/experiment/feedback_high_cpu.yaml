# @package _global_
# feedback_high at paper_cpu's budget.
defaults:
  - /budget: cpu
  - override /feedback: high
name: feedback_high_cpu
