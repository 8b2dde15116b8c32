# @package model
# The sensor-modality attention gate of Eqs. 2-4: A = sigmoid(softmax(tanh(W_A [x_IO, x_Cf]))).
attention: true
