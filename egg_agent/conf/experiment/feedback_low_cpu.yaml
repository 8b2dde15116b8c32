# @package _global_
# feedback_low at paper_cpu's budget.
defaults:
  - /budget: cpu
  - override /feedback: low
name: feedback_low_cpu
