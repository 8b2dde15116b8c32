# @package model
# A gate variant (issue 20; not in the paper): A = D * softmax(tanh(W_A [x_IO, x_Cf])), mean 1 over the IO dims.
attention: true
attention_kind: scaled_softmax
