# The paper's model: MTRNN with sensor-modality attention (its settings are the `model` node, Table II).
name: mtrnn
