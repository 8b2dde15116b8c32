# ModelConfig defaults (egg_agent/modules/config.py): the paper's CAE + attention MTRNN.
