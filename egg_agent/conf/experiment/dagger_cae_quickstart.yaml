# @package _global_
# dagger_quickstart (not in the paper) with the CAEs retrained after every DAgger round on the demos' and
# the rounds' frames (8 more CAE epochs a round), then every feature re-encoded: the policy's own stirring
# makes egg layouts the demos' frames never show, and the exit must be seen in those features.
defaults:
  - dagger_quickstart
name: dagger_cae_quickstart
train:
  dagger:
    cae_epochs: 8
