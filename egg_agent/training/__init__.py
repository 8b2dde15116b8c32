"""Training: the stages cae -> features -> mtrnn (:mod:`.trainer`) and their checkpoints (:mod:`.checkpoint`)."""
