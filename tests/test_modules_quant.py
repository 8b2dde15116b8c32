"""Inference-time weight compression (ModelConfig.inference_weights, egg_agent/modules/quant.py).

Documented tolerances (int8 weight-only per output channel, bf16 activations), with trained-like
weights at the paper's sizes (128x128 images, 8,192 x 1,000 FC): image features (sigmoid outputs in
[0, 1]) within FEATURE_ATOL of fp32, MTRNN outputs y_IO within Y_ATOL and actions within ACTION_ATOL rad
over several recurrent steps. A single int8 layer: max abs error <= LAYER_RTOL * max |fp32 output|.
"""

import json
from dataclasses import asdict

import pytest
import torch
from tensordict import TensorDict

from egg_agent.data.normalize import DEFAULT_RANGES, Normalizer
from egg_agent.errors import ConfigError
from egg_agent.policy.cae import DeployedEncoders
from egg_agent.policy.config import CAEConfig, ModelConfig, MTRNNConfig, validate
from egg_agent.policy.fast.quant import (
    BF16Linear,
    Int8Linear,
    quantize_for_inference,
    quantize_int8_per_channel,
    weights_bytes,
)
from egg_agent.policy.model import build_model, load_policy_checkpoint, make_policy

FEATURE_ATOL = 0.02
Y_ATOL = 0.02
ACTION_ATOL = 0.02
LAYER_RTOL = 0.02
VIEWS = ("whole", "trimmed")


def _normalizer():
    return Normalizer({"motor": (-torch.full((7,), 2.0), torch.full((7,), 1.0)), "torque": (-torch.full((7,), 5.0), torch.full((7,), 5.0)),
                       "tactile": (torch.zeros(4), torch.full((4,), 3.0))}, DEFAULT_RANGES)


def _trained_like(model, seed=0):
    """Rescale the encoder FC weights so that pre-activations are O(1) and the features spread over (0, 1)
    (default init leaves every feature near 0.5, which would hide quantisation error)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for cae in model.caes.values():
            fc1, fc2 = [m for m in cae.encoder if isinstance(m, torch.nn.Linear)]
            fc1.weight.copy_(torch.randn(fc1.weight.shape, generator=g) * 3.0 / fc1.in_features ** 0.5)
            fc2.weight.copy_(torch.randn(fc2.weight.shape, generator=g) * 6.0 / fc2.in_features ** 0.5)
    return model


def _obs(cfg, n_steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = cfg.cae.image_size
    return [TensorDict({"observation": {"joint_angle": torch.rand(7, generator=g) - 0.5, "joint_torque": torch.randn(7, generator=g),
                                        "tactile": torch.rand(4, generator=g),
                                        "image": {v: torch.randint(0, 256, (3, s, s), generator=g, dtype=torch.uint8) for v in VIEWS}},
                        "is_init": torch.tensor([t == 0])}, []) for t in range(n_steps)]


def _rollout(policy, obs):
    outs, state = [], None
    for td in obs:
        td = td.clone()
        if state is not None:
            td["mtrnn", "state"] = state
        out = policy(td)
        state = out["next", "mtrnn", "state"]
        outs.append(out)
    return outs


@pytest.mark.parametrize("k,n", [(8192, 1000), (1000, 30), (1000, 20), (13, 7), (128, 8)])
def test_int8_linear_close_to_fp32_all_shapes(k, n):
    # K = 1000 / 13 exercise the K padding (the int8pack kernel is wrong for K not a multiple of 16)
    torch.manual_seed(0)
    lin = torch.nn.Linear(k, n)
    q = Int8Linear(lin)
    for m in (1, 3, 17):
        x = torch.rand(m, k)
        with torch.no_grad():
            ref, y = lin(x), q(x)
        assert y.shape == ref.shape and y.dtype == torch.float32 and torch.isfinite(y).all()
        assert float((y - ref).abs().max()) <= LAYER_RTOL * float(ref.abs().max())
    with torch.no_grad():
        torch.testing.assert_close(q(torch.rand(2, 5, k)).shape, torch.Size([2, 5, n]))


def test_per_channel_quantisation_error_bound():
    w = torch.randn(64, 96) * torch.logspace(-3, 1, 64)[:, None]  # rows of very different scales
    w[3] = 0.0
    q, s = quantize_int8_per_channel(w)
    assert q.dtype == torch.int8 and int(q.abs().max()) <= 127
    assert ((q.float() * s[:, None] - w).abs() <= s[:, None] / 2 + 1e-12).all()
    assert (q[3] == 0).all()


def test_deployed_int8_policy_close_to_fp32_and_carries_state():
    torch.manual_seed(0)
    cfg = ModelConfig()  # paper sizes: 128x128, 8,192 x 1,000 FC, 68-dim IO
    assert cfg.inference_weights == "int8"
    model = _trained_like(build_model(cfg).eval())
    norm = _normalizer()
    ref = make_policy(cfg, norm, model, image_input="image")  # training composition, fp32
    dep = make_policy(cfg, norm, model, image_input="image", inference=True)
    enc = [m for m in dep.modules() if isinstance(m, DeployedEncoders)]
    assert len(enc) == 1 and enc[0].mode == "int8"
    assert sum(isinstance(m, Int8Linear) for m in dep.modules()) == 2  # the two 8,192 x 1,000 layers only
    assert weights_bytes(dep) < 0.3 * weights_bytes(make_policy(cfg, norm, model, "image", inference=True, inference_weights="fp32"))
    obs = _obs(cfg, 6)
    with torch.inference_mode():
        r_out, d_out = _rollout(ref, obs), _rollout(dep, obs)
    feats = torch.stack([o["observation", "feature", v] for o in r_out for v in ("whole",)])
    assert float(feats.std()) > 0.1  # trained-like: features spread over (0, 1)
    for r, d in zip(r_out, d_out):
        for v in VIEWS:
            assert float((r["observation", "feature", v] - d["observation", "feature", v]).abs().max()) < FEATURE_ATOL
        assert float((r["mtrnn", "y_io"] - d["mtrnn", "y_io"]).abs().max()) < Y_ATOL
        assert float((r["action"] - d["action"]).abs().max()) < ACTION_ATOL
    # the recurrent state is carried: step 1 continues from step 0's state, which is not zero
    assert d_out[0]["next", "mtrnn", "state", "y_io"].abs().sum() > 0
    torch.testing.assert_close(d_out[1]["mtrnn", "state", "y_io"], d_out[0]["next", "mtrnn", "state", "y_io"])
    fresh = dep(obs[1].clone())  # same observation without the state: a different output
    assert not torch.allclose(fresh["mtrnn", "y_io"], d_out[1]["mtrnn", "y_io"])
    # the model itself is untouched (fp32 parameters, no compressed layers)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert not any(isinstance(m, (Int8Linear, BF16Linear)) for m in model.modules())


def test_deployed_fp32_and_bf16_match_training_composition():
    torch.manual_seed(1)
    cfg = ModelConfig(cae=CAEConfig(image_size=32, fc_hidden=64), mtrnn=MTRNNConfig(cf_size=8, cs_size=3), inference_min_numel=0)
    model = _trained_like(build_model(cfg).eval())
    norm = _normalizer()
    ref = make_policy(cfg, norm, model)
    obs = _obs(cfg, 3)
    with torch.no_grad():
        r_out = _rollout(ref, obs)
        f_out = _rollout(make_policy(cfg, norm, model, inference=True, inference_weights="fp32"), obs)
        b_out = _rollout(make_policy(cfg, norm, model, inference=True, inference_weights="bf16"), obs)
        i_out = _rollout(make_policy(cfg, norm, model, inference=True), obs)  # min_numel 0: all 4 FC layers int8
    for r, f, b, i in zip(r_out, f_out, b_out, i_out):
        torch.testing.assert_close(f["action"], r["action"], atol=1e-5, rtol=0)  # grouped conv path == per-view CAEs
        for v in VIEWS:
            torch.testing.assert_close(f["observation", "feature", v], r["observation", "feature", v], atol=1e-5, rtol=0)
            assert float((b["observation", "feature", v] - r["observation", "feature", v]).abs().max()) < FEATURE_ATOL
            assert float((i["observation", "feature", v] - r["observation", "feature", v]).abs().max()) < FEATURE_ATOL
    # float images in [0, 1] give the same features as uint8
    enc = next(m for m in make_policy(cfg, norm, model, inference=True).modules() if isinstance(m, DeployedEncoders))
    td = obs[0].clone()
    with torch.no_grad():
        a = enc(td.clone())["observation", "feature", "whole"]
        td["observation", "image", "whole"] = td["observation", "image", "whole"].float() / 255
        torch.testing.assert_close(enc(td)["observation", "feature", "whole"], a, atol=1e-5, rtol=0)


def test_no_attention_deployed_gives_ones():
    cfg = ModelConfig(cae=CAEConfig(image_size=16, fc_hidden=16), mtrnn=MTRNNConfig(cf_size=6, cs_size=3), attention=False,
                      inference_min_numel=0)
    policy = make_policy(cfg, _normalizer(), build_model(cfg).eval(), inference=True)
    with torch.no_grad():
        out = _rollout(policy, _obs(cfg, 2))
    for o in out:
        assert torch.equal(o["mtrnn", "attention"], torch.ones(68))


def test_config_validation():
    validate(ModelConfig(inference_weights="fp32"))
    validate(ModelConfig(inference_weights="bf16"))
    with pytest.raises(ConfigError, match="model.inference_weights"):
        validate(ModelConfig(inference_weights="int4"))
    with pytest.raises(ConfigError, match="model.inference_min_numel"):
        validate(ModelConfig(inference_min_numel=-1))


def test_load_policy_checkpoint_deploys_int8_and_keeps_fp32_model(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig(cae=CAEConfig(image_size=32, fc_hidden=64), mtrnn=MTRNNConfig(cf_size=6, cs_size=3), inference_min_numel=5000)
    model = build_model(cfg)
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    path = tmp_path / "ckpt.pt"
    torch.save({"model": sd, "normalizer": _normalizer().state_dict(), "config": json.dumps({"model": asdict(cfg)})}, path)
    policy, model2, cfg2, _ = load_policy_checkpoint(path)
    assert cfg2 == cfg
    assert sum(isinstance(m, Int8Linear) for m in policy.modules()) == 2  # the 512 x 64 FCs (>= 5000 weights; not 64 x MID)
    for k, v in model2.state_dict().items():  # the returned model is the checkpoint's fp32 model
        assert v.dtype == sd[k].dtype and torch.equal(v, sd[k])
    p32, *_ = load_policy_checkpoint(path, inference_weights="fp32")
    plain, *_ = load_policy_checkpoint(path, inference=False)
    assert not any(isinstance(m, (Int8Linear, DeployedEncoders)) for m in plain.modules())
    obs = _obs(cfg, 3)
    with torch.no_grad():
        a8 = torch.stack([o["action"] for o in _rollout(policy, obs)])
        a32 = torch.stack([o["action"] for o in _rollout(p32, obs)])
        ap = torch.stack([o["action"] for o in _rollout(plain, obs)])
    torch.testing.assert_close(a32, ap, atol=1e-5, rtol=0)
    assert float((a8 - ap).abs().max()) < ACTION_ATOL
    # the deployed policy still exposes the MTRNN primer for TorchRL envs
    from torchrl.modules.utils import get_primers_from_module

    assert get_primers_from_module(policy) is not None


def test_quantize_for_inference_copies_structure_shares_tensors():
    net = torch.nn.Sequential(torch.nn.Linear(64, 32), torch.nn.ReLU(), torch.nn.Linear(32, 4))
    q = quantize_for_inference(net, "int8", min_numel=1000)
    assert isinstance(q[0], Int8Linear) and isinstance(q[2], torch.nn.Linear) and isinstance(net[0], torch.nn.Linear)
    assert q[2].weight is net[2].weight  # small layer shared, not copied
    x = torch.rand(5, 64)
    with torch.no_grad():
        assert float((q(x) - net(x)).abs().max()) <= LAYER_RTOL * float(net(x).abs().max())
    assert quantize_for_inference(net, "fp32")[0].weight is net[0].weight
    with pytest.raises(ValueError):
        quantize_for_inference(net, "int4")
