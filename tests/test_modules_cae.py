"""CAE per Table I: shapes at 128x128 and another size, uint8 handling, the encoder tensordict module."""

import pytest
import torch
from tensordict import TensorDict

from egg_agent.modules.cae import CAE, make_encoder_module
from egg_agent.modules.config import CAEConfig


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
    cae = CAE(CAEConfig(image_size=16, fc_hidden=8), mid=20)
    enc = make_encoder_module(cae, "whole")
    img = torch.randint(0, 256, (2, 3, 3, 16, 16), dtype=torch.uint8)
    td = enc(TensorDict({("observation", "image", "whole"): img}, [2, 3]))
    feat = td["observation", "feature", "whole"]
    assert feat.shape == (2, 3, 20) and feat.dtype == torch.float32
    with torch.no_grad():
        torch.testing.assert_close(feat[1, 2], cae.encoder((img[1, 2].float() / 255).unsqueeze(0))[0])
    with pytest.raises(ValueError, match="expected images"):
        cae.encode(torch.zeros(1, 3, 8, 8))
