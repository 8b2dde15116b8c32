# @package _global_
# The README's main job (`make demo`, egg_agent/commands/demo.py): the paper's model at the quickstart size.
defaults:
  - /budget: quickstart
name: quickstart
