"""Policy composition: normalise -> CAE -> T[t] -> MTRNN -> de-normalised action; running inside a
TorchRL Collector with the MTRNN state carried by its primer; checkpoint round trip."""

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module

from egg_agent.data.normalize import DEFAULT_RANGES, Normalizer
from egg_agent.policy.config import CAEConfig, ModelConfig, MTRNNConfig
from egg_agent.policy.io import io_layout
from egg_agent.policy.model import build_model, load_policy_checkpoint, make_io_module, make_policy

SENSORS = ["torque", "tactile", "motor"]


def _normalizer():
    return Normalizer(
        {"motor": (-torch.full((7,), 2.0), torch.full((7,), 1.0)), "torque": (-torch.full((7,), 5.0), torch.full((7,), 5.0)),
         "tactile": (torch.zeros(4), torch.full((4,), 3.0))},
        DEFAULT_RANGES,
    )


class FakeArmEnv(EnvBase):
    """A tiny env with the data schema's sensors (and optional small images); episodes of `horizon` steps."""

    def __init__(self, horizon=5, image_size=0, seed=0):
        super().__init__(batch_size=[])
        self.horizon, self.image_size = horizon, image_size
        obs = {
            "joint_angle": Unbounded(shape=(7,)), "joint_torque": Unbounded(shape=(7,)), "tactile": Unbounded(shape=(4,)),
        }
        if image_size:
            img = Bounded(0, 255, shape=(3, image_size, image_size), dtype=torch.uint8)
            obs["image"] = Composite(whole=img, trimmed=img.clone())
        self.observation_spec = Composite(observation=Composite(**obs))
        self.action_spec = Unbounded(shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self._set_seed(seed)

    def _obs(self):
        g = self._gen
        obs = {"joint_angle": torch.rand(7, generator=g) - 0.5, "joint_torque": torch.randn(7, generator=g),
               "tactile": torch.rand(4, generator=g)}
        if self.image_size:
            s = self.image_size
            obs["image"] = {v: torch.randint(0, 256, (3, s, s), generator=g, dtype=torch.uint8) for v in ("whole", "trimmed")}
        return TensorDict({"observation": obs}, [])

    def _reset(self, td):
        self._t = 0
        return self._obs()

    def _step(self, td):
        self._t += 1
        out = self._obs()
        out["reward"] = torch.zeros(1)
        out["done"] = out["terminated"] = torch.tensor([self._t >= self.horizon])
        return out

    def _set_seed(self, seed):
        self._gen = torch.Generator().manual_seed(int(seed or 0))


def _cfg(**kw):
    return ModelConfig(modalities=SENSORS, mtrnn=MTRNNConfig(cf_size=6, cs_size=3), **kw)


def test_io_layout_sizes():
    assert io_layout(ModelConfig())[-1] == ("motor", 61, 68)
    assert [m for m, _, _ in io_layout(ModelConfig())] == ["image_whole", "image_trimmed", "torque", "tactile", "motor"]
    assert io_layout(_cfg()) == [("torque", 0, 7), ("tactile", 7, 11), ("motor", 11, 18)]


def test_action_is_denormalised_radians():
    torch.manual_seed(0)
    norm = _normalizer()
    policy = make_policy(_cfg(), norm)
    td = TensorDict({("observation", "joint_angle"): torch.rand(4, 7), ("observation", "joint_torque"): torch.randn(4, 7),
                     ("observation", "tactile"): torch.rand(4, 4), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    out = policy(td)
    y_mot = out["mtrnn", "y_io"][..., 11:18]
    # motor stats [-2, 1] rad <-> [-0.9, 0.9]
    torch.testing.assert_close(out["action"], -2.0 + (y_mot + 0.9) / 1.8 * 3.0)
    torch.testing.assert_close(out["normalized", "motor"], -0.9 + 1.8 * (td["observation", "joint_angle"] + 2.0) / 3.0)
    torch.testing.assert_close(out["mtrnn", "input"][..., 11:18], out["normalized", "motor"])


def test_policy_with_images_and_precomputed_features():
    torch.manual_seed(0)
    cfg = ModelConfig(cae=CAEConfig(image_size=16, fc_hidden=12), mtrnn=MTRNNConfig(cf_size=6, cs_size=3))
    model = build_model(cfg)
    env = FakeArmEnv(image_size=16)
    td = env.reset()
    td["is_init"] = torch.ones(1, dtype=torch.bool)
    out = make_policy(cfg, _normalizer(), model)(td.clone())
    assert out["mtrnn", "input"].shape == (68,) and out["action"].shape == (7,)
    # feature mode reads ("observation","feature",view) instead of encoding
    feat_td = td.clone()
    feat_td["observation", "feature", "whole"] = out["observation", "feature", "whole"]
    feat_td["observation", "feature", "trimmed"] = out["observation", "feature", "trimmed"]
    del feat_td["observation", "image"]
    out2 = make_policy(cfg, _normalizer(), model, image_input="feature")(feat_td)
    torch.testing.assert_close(out2["action"], out["action"])
    with pytest.raises(ValueError):
        make_io_module(cfg, _normalizer(), None, image_input="image")


def test_policy_in_collector_carries_state():
    torch.manual_seed(0)
    cfg = _cfg()
    policy = make_policy(cfg, _normalizer())
    env = TransformedEnv(FakeArmEnv(horizon=5), InitTracker())
    env.append_transform(get_primers_from_module(policy))
    collector = Collector(env, policy, frames_per_batch=12, total_frames=12)
    with torch.no_grad():
        data = next(iter(collector))
    collector.shutdown()
    assert data.shape == (12,)
    init = data["is_init"].squeeze(-1)
    assert init[[0, 5, 10]].all() and init.sum() == 3
    st = data["mtrnn", "state", "y_io"]
    assert torch.equal(st[0], torch.zeros(18)) and st[1].abs().sum() > 0  # state carried from step 0 to 1
    torch.testing.assert_close(st[1:5], data["next", "mtrnn", "state", "y_io"][0:4])
    # re-running the collected trajectory in sequence mode reproduces the collected outputs
    replay = data.select(("observation",), "is_init", ("mtrnn", "state")).clone().unsqueeze(0)
    with torch.no_grad(), set_recurrent_mode(True):
        seq = policy(replay)
    torch.testing.assert_close(seq["mtrnn", "y_io"][0], data["mtrnn", "y_io"], atol=1e-6, rtol=0)
    torch.testing.assert_close(seq["action"][0], data["action"], atol=1e-5, rtol=0)


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = _cfg(attention=False)
    model = build_model(cfg)
    norm = _normalizer()
    from dataclasses import asdict

    path = tmp_path / "ckpt.pt"
    torch.save({"model": model.state_dict(), "normalizer": norm.state_dict(), "config": json.dumps({"model": asdict(cfg)})}, path)
    policy, model2, cfg2, _ = load_policy_checkpoint(path)
    assert cfg2 == cfg
    td = TensorDict({("observation", "joint_angle"): torch.rand(7), ("observation", "joint_torque"): torch.randn(7),
                     ("observation", "tactile"): torch.rand(4), "is_init": torch.ones(1, dtype=torch.bool)}, [])
    torch.testing.assert_close(policy(td.clone())["action"], make_policy(cfg, norm, model)(td.clone())["action"])


def test_normalisation_matches_normalizer_including_constant_dims():
    norm = Normalizer({"motor": (torch.tensor([-3.0, 0.5, 1.0, 0, 0, 0, 0]), torch.tensor([-2.9, 0.5, 2.0, 1, 1, 1, 1]))}, DEFAULT_RANGES)
    from egg_agent.policy.model import MotorAction, NormalizeSensors

    x = torch.tensor([[-2.95, 0.5, 1.7, 0.2, 0.3, 0.4, 0.9]])
    td = NormalizeSensors(norm, ["motor"])(TensorDict({("observation", "joint_angle"): x}, [1]))
    torch.testing.assert_close(td["normalized", "motor"], norm.normalize("motor", x), atol=2e-6, rtol=0)
    y = torch.rand(1, 7) * 1.8 - 0.9
    torch.testing.assert_close(MotorAction(norm, [("motor", 0, 7)])(y), norm.denormalize("motor", y), atol=2e-6, rtol=0)


def test_checkpoint_from_before_latent_norm_loads_without_it(tmp_path):
    """A checkpoint whose config has no cae.latent_norm was built without the latent batch norm."""
    from dataclasses import asdict, replace

    torch.manual_seed(0)
    cfg = ModelConfig(cae=CAEConfig(image_size=16, fc_hidden=12, latent_norm="none"),
                      mtrnn=MTRNNConfig(cf_size=6, cs_size=3))
    model = build_model(cfg)
    old = asdict(cfg)
    del old["cae"]["latent_norm"]
    path = tmp_path / "old.pt"
    torch.save({"model": model.state_dict(), "normalizer": _normalizer().state_dict(),
                "config": json.dumps({"model": old})}, path)
    _, model2, cfg2, _ = load_policy_checkpoint(path)
    assert cfg2.cae.latent_norm == "none" and cfg2 == cfg
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in model2.modules())
    new = build_model(replace(cfg, cae=replace(cfg.cae, latent_norm="batch")))
    assert sum(isinstance(m, torch.nn.BatchNorm1d) for m in new.modules()) == 2  # one per view
