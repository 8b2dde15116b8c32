# @package model
# A gate variant (issue 20; not in the paper): A = sigmoid(W_A [x_IO, x_Cf]), independent gates in (0, 1).
attention: true
attention_kind: sigmoid
