"""CAE per Table I: shapes at 128x128 and another size, uint8 handling, the encoder tensordict module."""

import pytest
import torch
from tensordict import TensorDict

from egg_agent.policy.cae import CAE, make_encoder_module
from egg_agent.policy.config import CAEConfig


def test_cae_table1_shapes_128():
    cae = CAE(CAEConfig(), mid=20)
    assert cae.encoder[7].in_features == 8192 and cae.encoder[7].out_features == 1000  # FC 8,192 -> 1,000
    convs = [m for m in cae.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.stride) for c in convs] == [(3, 8, (2, 2)), (8, 16, (2, 2)), (16, 32, (2, 2))]
    x = torch.randint(0, 256, (2, 3, 128, 128), dtype=torch.uint8)
    h = x.float() / 255
    sizes = []
    for m in cae.encoder:
        h = m(h)
        if isinstance(m, torch.nn.Conv2d):
            sizes.append(tuple(h.shape[1:]))
    assert sizes == [(8, 64, 64), (16, 32, 32), (32, 16, 16)]
    with torch.no_grad():
        rec, z = cae(x)
    assert z.shape == (2, 20) and rec.shape == (2, 3, 128, 128)
    assert (z > 0).all() and (z < 1).all() and (rec >= 0).all() and (rec <= 1).all()  # sigmoid latent / output


@pytest.mark.parametrize("size,kernel", [(32, 4), (24, 3)])
def test_cae_other_sizes(size, kernel):
    cae = CAE(CAEConfig(image_size=size, kernel=kernel, fc_hidden=50), mid=30)
    assert cae.encoder[7].in_features == 32 * (size // 8) ** 2
    x = torch.rand(5, 3, size, size)
    with torch.no_grad():
        rec, z = cae(x)
    assert rec.shape == x.shape and z.shape == (5, 30)


def test_cae_relu_output_option():
    cae = CAE(CAEConfig(image_size=16, fc_hidden=8, output_activation="relu"), mid=4)
    assert isinstance(cae.decoder[-1], torch.nn.ReLU)


def test_encoder_module_uint8_and_leading_dims():
    torch.manual_seed(0)
    cae = CAE(CAEConfig(image_size=16, fc_hidden=8), mid=20).eval()  # (batch norm: per-frame in eval mode)
    enc = make_encoder_module(cae, "whole")
    img = torch.randint(0, 256, (2, 3, 3, 16, 16), dtype=torch.uint8)
    td = enc(TensorDict({("observation", "image", "whole"): img}, [2, 3]))
    feat = td["observation", "feature", "whole"]
    assert feat.shape == (2, 3, 20) and feat.dtype == torch.float32
    with torch.no_grad():
        torch.testing.assert_close(feat[1, 2], cae.encoder((img[1, 2].float() / 255).unsqueeze(0))[0])
    with pytest.raises(ValueError, match="expected images"):
        cae.encode(torch.zeros(1, 3, 8, 8))


def _near_identical_frames(n: int = 64, size: int = 16) -> torch.Tensor:
    """A static scene with a small moving blob: frames that differ little, like the sim's head camera."""
    g = torch.Generator().manual_seed(0)
    base = torch.rand(3, size, size, generator=g) * 0.5 + 0.25
    x = base.expand(n, 3, size, size).clone()
    for i in range(n):
        r, c = (i * 3) % (size - 3), (i * 5) % (size - 3)
        x[i, :, r:r + 3, c:c + 3] = 0.95
    return x


@pytest.mark.parametrize("norm,informative", [("batch", True), ("none", False)])
def test_latent_batch_norm_keeps_the_features_informative(norm, informative):
    """Table I's plain sigmoid latent saturates on frames that differ little (every feature -> 1 for every
    frame: the features carry nothing); the latent batch normalisation keeps them varying."""
    torch.manual_seed(0)
    cae = CAE(CAEConfig(image_size=16, fc_hidden=64, latent_norm=norm), mid=8)
    x = _near_identical_frames()
    opt = torch.optim.Adam(cae.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(150):
        xb = x[torch.randint(0, len(x), (16,), generator=g)]
        loss = torch.nn.functional.mse_loss(cae(xb)[0], xb)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        z = cae.eval().encode(x)
    spread = float(z.std(0).mean())
    assert (spread > 0.05) == informative, spread


def test_latent_batch_norm_is_folded_for_inference():
    from egg_agent.policy.cae import DeployedEncoders, latent_linear

    torch.manual_seed(0)
    cae = CAE(CAEConfig(image_size=16, fc_hidden=8), mid=6)
    bn = next(m for m in cae.encoder if isinstance(m, torch.nn.BatchNorm1d))
    with torch.no_grad():  # non-trivial statistics and affine parameters, as after training
        bn.running_mean.uniform_(-2, 2)
        bn.running_var.uniform_(0.5, 3)
        bn.weight.uniform_(0.5, 2)
        bn.bias.uniform_(-1, 1)
    cae.eval()
    img = torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8)
    h = cae.encoder[:-3](img.float() / 255)  # up to the last FC layer's input
    fc = [m for m in cae.encoder if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        torch.testing.assert_close(latent_linear(cae)(h), bn(fc(h)))
        dep = DeployedEncoders({"whole": cae})
        out = dep(TensorDict({("observation", "image", "whole"): img}, [4]))["observation", "feature", "whole"]
        torch.testing.assert_close(out, cae.encode(img), atol=1e-5, rtol=1e-4)
