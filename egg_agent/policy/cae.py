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
import torch.nn.functional as F
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from egg_agent.policy.config import CAEConfig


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
        enc += [nn.Flatten(), nn.Linear(flat, int(cfg.fc_hidden)), nn.ReLU(), nn.Linear(int(cfg.fc_hidden), mid)]
        if cfg.latent_norm == "batch":
            enc.append(nn.BatchNorm1d(mid))
        enc.append(nn.Sigmoid())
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


def latent_linear(cae: CAE) -> nn.Linear:
    """The encoder's last FC layer with the latent batch normalisation (``latent_norm="batch"``, its running
    statistics: inference) folded in: ``BN(W h + b) = (g / s) W h + (g / s)(b - mu) + beta``, s = sqrt(var + eps)."""
    fcs = [m for m in cae.encoder if isinstance(m, nn.Linear)]
    bns = [m for m in cae.encoder if isinstance(m, nn.BatchNorm1d)]
    fc = fcs[-1]
    if not bns:
        return fc
    bn = bns[0]
    with torch.no_grad():
        k = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        out = nn.Linear(fc.in_features, fc.out_features)
        out.weight.copy_(fc.weight * k[:, None])
        out.bias.copy_((fc.bias - bn.running_mean) * k + bn.bias)
    return out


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


class DeployedEncoders(TensorDictModuleBase):
    """Inference-only encoders of several views in one module (the deployed policy's hot path).

    Same maths as :meth:`CAE.encode` per view, restructured for batch-1 CPU latency:

    - the views' convolutions run as ONE grouped convolution per layer (groups = number of views, the
      views' kernels stacked along the output channels; channels-last kernels, oneDNN); the
      uint8 -> [0, 1] scaling is folded into the first layer's kernels;
    - the encoder FC layers are the compressed copies of :func:`egg_agent.policy.fast.quant.quantize_linear`
      (``mode`` = ``ModelConfig.inference_weights``; "fp32" keeps them);
    - no per-view TensorDictModule wrapper (one module call per step).

    The CAEs' own parameters are not referenced (only derived copies), so the module holds exactly the
    tensors a step reads. ``("observation","image",view)`` -> ``("observation","feature",view)``.
    """

    def __init__(self, caes: dict[str, CAE], mode: str = "fp32", min_numel: int = 0):
        super().__init__()
        from egg_agent.policy.fast.quant import quantize_linear

        self.views = list(caes)
        if not self.views:
            raise ValueError("DeployedEncoders: no views")
        first = caes[self.views[0]]
        self.image_size, self.feat_shape = first.image_size, first.feat_shape
        self.mids = [caes[v].mid for v in self.views]
        self.in_keys = [("observation", "image", v) for v in self.views]
        self.out_keys = [("observation", "feature", v) for v in self.views]
        self.mode = mode
        g = len(self.views)
        per_view = [[m for m in caes[v].encoder if isinstance(m, nn.Conv2d)] for v in self.views]
        self._conv_args = []
        for i, convs in enumerate(zip(*per_view)):
            c0 = convs[0]
            if any(c.weight.shape != c0.weight.shape or c.stride != c0.stride or c.padding != c0.padding for c in convs):
                raise ValueError("DeployedEncoders: the views' CAEs differ in their convolutions")
            w = torch.cat([c.weight.detach() for c in convs]).to(torch.float32)
            b = torch.cat([c.bias.detach() for c in convs]).to(torch.float32)
            self.register_buffer(f"conv{i}_w", w.contiguous(memory_format=torch.channels_last), persistent=False)
            self.register_buffer(f"conv{i}_b", b.contiguous(), persistent=False)
            self._conv_args.append((c0.stride, c0.padding))
        self.register_buffer("conv0_w_u8", (self.conv0_w / 255.0).contiguous(memory_format=torch.channels_last),
                             persistent=False)
        self.groups = g
        heads = []
        for v in self.views:
            fcs = [m for m in caes[v].encoder if isinstance(m, nn.Linear)]
            fc1, fc2 = fcs[0], latent_linear(caes[v])
            heads.append(nn.ModuleList([quantize_linear(fc1, mode, min_numel), quantize_linear(fc2, mode, min_numel)]))
        self.heads = nn.ModuleList(heads)

    def forward(self, td):
        s = self.image_size
        imgs = [td.get(k) for k in self.in_keys]
        want = (3, s, s)
        for k, x in zip(self.in_keys, imgs):
            if tuple(x.shape[-3:]) != want:
                raise ValueError(f"CAE: expected images [..., {want[0]}, {want[1]}, {want[2]}] at {k}, got {tuple(x.shape)}")
        lead = imgs[0].shape[:-3]
        u8 = all(x.dtype == torch.uint8 for x in imgs)
        if not u8:
            imgs = [to_unit_float(x) for x in imgs]
        x = imgs[0].reshape(-1, 3, s, s) if len(imgs) == 1 else torch.cat([x.reshape(-1, 3, s, s) for x in imgs], 1)
        x = x.to(torch.float32)  # NCHW input with channels-last kernels: the fastest variant measured
        for i, (stride, pad) in enumerate(self._conv_args):
            w = self.conv0_w_u8 if i == 0 and u8 else getattr(self, f"conv{i}_w")
            x = torch.relu_(F.conv2d(x, w, getattr(self, f"conv{i}_b"), stride, pad, 1, self.groups))
        n = x.shape[0]
        x = x.contiguous().view(n, self.groups, -1)  # NCHW flatten order per view, as nn.Flatten
        for gi, (key, head, mid) in enumerate(zip(self.out_keys, self.heads, self.mids)):
            h = torch.relu_(head[0](x[:, gi]))
            td.set(key, torch.sigmoid(head[1](h)).reshape(*lead, mid))
        return td
