"""Learning modules: CAE, modality attention, MTRNN, policy (paper, Method section)."""
