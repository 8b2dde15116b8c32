# @package model
# A gate variant (issue 20; not in the paper): one gate per modality, M * softmax over the M modalities of
# W_A [x_IO, x_Cf] (M outputs), broadcast over each modality's dims (Ichiwara et al., ICRA 2024).
attention: true
attention_kind: modality
