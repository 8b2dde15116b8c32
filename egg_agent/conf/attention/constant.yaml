# @package model
# No gate, a constant A on every IO dimension: 0.5037, the trained Eq. 4 gate's mean (it keeps the
# gate's scale and drops its modulation; docs/results.md, run 6).
attention: false
fixed_attention: 0.5037
