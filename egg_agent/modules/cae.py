"""Convolutional autoencoder (paper, Sec. "CAE", Table I, Eq. 1).

Encoder: three stride-2 convolutions 3 -> 8 -> 16 -> 32 channels (ReLU), FC 32*(S/8)^2 -> 1000 (ReLU),
FC 1000 -> MID (sigmoid; MID = 20 whole / 30 trimmed view). Decoder mirrored: FC MID -> 1000 (ReLU),
FC 1000 -> 32*(S/8)^2 (ReLU), three stride-2 transposed convolutions 32 -> 16 -> 8 -> 3 (ReLU, ReLU,
then the output activation). At S = 128 the FC width is 8,192 as in Table I.

Deviation (configurable, ``CAEConfig.output_activation``): Table I lists ReLU for the last
deconvolution; we default to sigmoid, since the targets are images in [0, 1] and a sigmoid keeps the
reconstruction there (no dead, unbounded output). ``"relu"`` reproduces the table literally.

Kernel size k (config) with padding (k - 1) // 2 (and output_padding k % 2 on the decoder) halves /
doubles the size exactly, so any image size divisible by 8 works. The latent (MID, sigmoid outputs in
[0, 1]) is the image feature x_ImgFeature[t] of Eq. 5. Training minimises Eq. 1 (MSE) with Adam.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from egg_agent.modules.config import CAEConfig


class CAE(nn.Module):
    def __init__(self, cfg: CAEConfig, mid: int):
        super().__init__()
        ch = [3, *[int(c) for c in cfg.channels]]
        k, s = int(cfg.kernel), int(cfg.stride)
        pad, opad = (k - 1) // 2, k % 2
        self.image_size, self.mid = int(cfg.image_size), int(mid)
        self.feat_hw = self.image_size // (s ** (len(ch) - 1))
        self.feat_shape = (ch[-1], self.feat_hw, self.feat_hw)
        flat = ch[-1] * self.feat_hw * self.feat_hw  # 8192 at 128x128
        enc: list[nn.Module] = []
        for cin, cout in zip(ch[:-1], ch[1:]):
            enc += [nn.Conv2d(cin, cout, k, s, pad), nn.ReLU()]
        enc += [nn.Flatten(), nn.Linear(flat, int(cfg.fc_hidden)), nn.ReLU(), nn.Linear(int(cfg.fc_hidden), mid), nn.Sigmoid()]
        self.encoder = nn.Sequential(*enc)
        dec: list[nn.Module] = [
            nn.Linear(mid, int(cfg.fc_hidden)), nn.ReLU(), nn.Linear(int(cfg.fc_hidden), flat), nn.ReLU(),
            nn.Unflatten(1, self.feat_shape),
        ]
        rev = ch[::-1]
        for i, (cin, cout) in enumerate(zip(rev[:-1], rev[1:])):
            dec.append(nn.ConvTranspose2d(cin, cout, k, s, pad, output_padding=opad))
            last = i == len(rev) - 2
            dec.append(nn.Sigmoid() if last and cfg.output_activation == "sigmoid" else nn.ReLU())
        self.decoder = nn.Sequential(*dec)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Image features [..., MID] of images [..., 3, S, S] (uint8 0..255 or float in [0, 1])."""
        x = to_unit_float(x)
        lead = x.shape[:-3]
        self._check(x)
        return self.encoder(x.reshape(-1, *x.shape[-3:])).reshape(*lead, self.mid)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        lead = z.shape[:-1]
        return self.decoder(z.reshape(-1, z.shape[-1])).reshape(*lead, 3, self.image_size, self.image_size)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(reconstruction, feature)``; the reconstruction loss is Eq. 1 against ``to_unit_float(x)``."""
        z = self.encode(x)
        return self.decode(z), z

    def _check(self, x):
        want = (3, self.image_size, self.image_size)
        if tuple(x.shape[-3:]) != want:
            raise ValueError(f"CAE: expected images [..., {want[0]}, {want[1]}, {want[2]}], got {tuple(x.shape)}")


def to_unit_float(x: torch.Tensor) -> torch.Tensor:
    """uint8 0..255 -> float32 / 255 (the paper's image normalisation to [0, 1]); floats pass through."""
    if x.dtype == torch.uint8:
        return x.to(torch.float32).div_(255.0)
    return x.to(torch.float32)


class _Encode(nn.Module):
    def __init__(self, cae: CAE):
        super().__init__()
        self.cae = cae

    def forward(self, x):
        return self.cae.encode(x)


def make_encoder_module(cae: CAE, view: str) -> TensorDictModule:
    """``("observation", "image", view)`` [..., 3, S, S] uint8 -> ``("observation", "feature", view)`` [..., MID]."""
    return TensorDictModule(_Encode(cae), in_keys=[("observation", "image", view)], out_keys=[("observation", "feature", view)])
