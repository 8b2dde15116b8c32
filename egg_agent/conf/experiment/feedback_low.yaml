# @package _global_
# Low feedback rates (0.4 motor / 0.2 others): trust the real inputs more.
defaults:
  - /budget: paper
  - override /feedback: low
name: feedback_low
