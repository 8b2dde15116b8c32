"""egg_agent: multimodal-attention MTRNN policy for stirring scrambled eggs (Saito et al.)."""

__version__ = "0.1.0"
