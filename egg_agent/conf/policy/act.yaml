# ACT (Zhao et al. 2023) through torchrl's ACTModel / ACTLoss on T[t] (egg_agent/policy/act.py), CPU sizes.
name: act
act:
  chunk_size: 10          # 4 s at 2.5 Hz
  hidden_dim: 128
  nheads: 4
  num_encoder_layers: 2   # the CVAE encoder
  num_decoder_layers: 1
  latent_dim: 32
  dim_feedforward: 512
  dropout: 0.1
  kl_weight: 10.0
  temporal_ensemble: true
  ensemble_m: 0.01        # ACT's exp(-m i), i = 0 the oldest chunk
  epochs: 50              # ~6k Adam steps on paper_cpu's demos (ACT: ~14k at batch 8)
  batch_size: 64
  lr: 1.0e-4
  weight_decay: 1.0e-4
