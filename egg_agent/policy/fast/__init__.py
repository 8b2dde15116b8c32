"""Training and inference speed-ups of the MTRNN, each tested equal to the readable cell of
:mod:`egg_agent.policy.mtrnn`: ``bptt`` (fused BPTT over whole sequences), ``ckernel`` (the same in a C
kernel compiled on first use), ``quant`` (int8 inference weights)."""
