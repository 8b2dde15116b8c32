# @package model
# The paper's ablation: no gate, A = 1 on every IO dimension.
attention: false
fixed_attention: 1.0
