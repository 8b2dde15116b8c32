"""EggDataset: storage, replay-buffer slices within episodes, padded episodes, normaliser, features."""

from __future__ import annotations

import pytest
import torch

from egg_agent.data import DataConfig, EggDataset, EpisodeWriter, NormConfig, validate_data_config
from egg_agent.data.normalize import Normalizer
from egg_agent.errors import ConfigError, DataError
from tests.fixtures.data_fixtures import make_episode

LENGTHS = (7, 12, 4, 9)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "d"
    w = EpisodeWriter(root, image_size=8)
    for i, T in enumerate(LENGTHS):
        w.append(make_episode(T, seed=i, image_size=8), {"key": str(i)})
    return EggDataset(root)


def test_storage(ds):
    td = ds.concatenated()
    assert td.batch_size == torch.Size([sum(LENGTHS)])
    assert type(td["action"]).__name__ == "MemoryMappedTensor"
    assert td["episode"].tolist() == sum(([i] * T for i, T in enumerate(LENGTHS)), [])
    assert td["is_init"][:, 0].nonzero().flatten().tolist() == [0, 7, 19, 23]
    assert torch.equal(td["observation", "image", "whole"][7:19], make_episode(12, seed=1, image_size=8)["observation", "image", "whole"])
    assert len(list(ds.cache_dir.glob("storage-*"))) == 1
    assert len(ds.to_storage()) == sum(LENGTHS)


def _check_slices(batch, L):
    assert batch.shape[-1] == L and batch.batch_dims == 2
    mask = batch["collector", "mask"]
    for b in range(batch.shape[0]):
        m = mask[b]
        n = int(m.sum())
        assert m[:n].all() and not m[n:].any()  # padding only at the end
        ep, t = batch["episode"][b, :n], batch["t"][b, :n]
        assert (ep == ep[0]).all()  # never crosses an episode boundary
        assert torch.equal(t, torch.arange(int(t[0]), int(t[0]) + n))
        assert n == min(L, LENGTHS[int(ep[0])] - int(t[0]))
        assert batch["is_init"][b, 0].item()


def test_replay_buffer_slices(ds):
    rb = ds.replay_buffer(slice_len=5, batch_episodes=3, seed=0, replacement=True)
    firsts = []
    for _ in range(10):
        b = rb.sample()
        assert b.shape == (3, 5)
        _check_slices(b, 5)
        firsts.append(b["index"].clone())
    rb2 = ds.replay_buffer(slice_len=5, batch_episodes=3, seed=0, replacement=True)
    assert torch.equal(rb2.sample()["index"], firsts[0])  # seeded


def test_replay_buffer_whole_episodes_epoch(ds):
    rb = ds.replay_buffer(slice_len=None, batch_episodes=2, seed=1)
    seen = []
    for b in rb:
        _check_slices(b, max(LENGTHS))
        assert (b["t"][:, 0] == 0).all()
        seen += b["episode"][:, 0].tolist()
        assert b["collector", "mask"].sum(1).tolist() == [LENGTHS[e] for e in b["episode"][:, 0].tolist()]
    assert sorted(seen) == list(range(len(LENGTHS)))


def test_padded_episodes(ds):
    td, mask = ds.padded_episodes()
    assert td.shape == (4, 12) and mask.sum(1).tolist() == list(LENGTHS)
    assert ("observation", "image", "whole") not in td.keys(include_nested=True)
    assert torch.equal(td["observation", "joint_angle"][2, :4], make_episode(4, seed=2)["observation", "joint_angle"])
    assert (td["action"][2, 4:] == 0).all()
    td, mask = ds.padded_episodes(keys=["action", ("observation", "tactile")], indices=[1, 0])
    assert td.shape == (2, 12) and set(td.keys(True, True)) == {"action", ("observation", "tactile")}


def test_normalizer(ds):
    norm = ds.fit_normalizer(NormConfig())
    assert isinstance(norm, Normalizer) and set(norm.stats) == {"motor", "torque", "tactile"}
    eps = [make_episode(T, seed=i) for i, T in enumerate(LENGTHS)]
    motor = torch.cat([torch.cat([e["observation", "joint_angle"], e["action"]]) for e in eps])
    assert torch.equal(norm.stats["motor"][0], motor.min(0).values)
    for mod, key, (lo, hi) in (("motor", ("observation", "joint_angle"), (-0.9, 0.9)),
                               ("tactile", ("observation", "tactile"), (-0.85, 0.85)),
                               ("torque", ("observation", "joint_torque"), (-0.9, 0.9))):
        y = norm.normalize(mod, torch.cat([e[key] for e in eps]))
        assert y.min() >= lo - 1e-5 and y.max() <= hi + 1e-5
        if mod != "motor":
            assert torch.allclose(y.min(0).values, torch.full((y.shape[1],), lo), atol=1e-5)
            assert torch.allclose(y.max(0).values, torch.full((y.shape[1],), hi), atol=1e-5)
    assert (ds.cache_dir / "normalizer.json").is_file()
    assert norm.ranges["tactile"] == (-0.85, 0.85)
    custom = ds.fit_normalizer({"motor": [-1, 1], "torque": [-0.5, 0.5], "tactile": [0, 1]}, save=False)
    assert custom.ranges["tactile"] == (0.0, 1.0)


def test_add_features(tmp_path):
    root = tmp_path / "d"
    w = EpisodeWriter(root)
    for i, T in enumerate((3, 5)):
        w.append(make_episode(T, seed=i, image_size=8), {})
    ds = EggDataset(root, cache_dir=tmp_path / "run_cache")
    assert ds.modality_info["image_whole"] == {"images": True, "features": False, "dim": None}
    ds.concatenated()
    old = ds.storage_fingerprint()
    feats = [torch.rand(3, 20), torch.rand(5, 20)]
    ds.add_features("whole", feats)
    assert ds.modality_info["image_whole"] == {"images": True, "features": True, "dim": 20}
    assert torch.equal(ds.load_episode(1)["observation", "feature", "whole"], feats[1])
    assert ds.storage_fingerprint() != old
    assert torch.equal(ds.concatenated()["observation", "feature", "whole"], torch.cat(feats))
    assert len(list((tmp_path / "run_cache").glob("storage-*"))) == 1  # the stale storage was removed
    again = EggDataset(root, cache_dir=tmp_path / "run_cache")  # features persist beside the data
    assert torch.equal(again.load_episode(0)["observation", "feature", "whole"], feats[0])
    assert not EggDataset(root, cache_dir=tmp_path / "other").modality_info["image_whole"]["features"]
    with pytest.raises(ValueError):
        ds.add_features("trimmed", [torch.rand(3, 30)])


def test_config_validation():
    cfg = DataConfig()
    assert cfg.norm.tactile == [-0.85, 0.85] and cfg.slice_len == 0 and cfg.image_size == 128
    validate_data_config(cfg)
    cfg.norm.motor = [1.0, -1.0]
    with pytest.raises(ConfigError, match="data.norm.motor"):
        validate_data_config(cfg)
    with pytest.raises(ConfigError, match="data.slice_len"):
        validate_data_config(DataConfig(slice_len=-1))
    from omegaconf import OmegaConf

    node = OmegaConf.structured(DataConfig)
    validate_data_config(node)
    assert node.cache_dir is None


def test_episodes_are_copy_on_write(ds):
    td = ds.load_episode(0)
    before = td["action"].clone()
    td["action"].add_(100.0)
    assert torch.equal(ds.load_episode(0)["action"], before)


def test_dataset_from_config(tmp_path):
    from egg_agent.data import dataset_from_config

    w = EpisodeWriter(tmp_path / "sim", image_size=8)
    w.append(make_episode(5, image_size=8), {"key": "x"})
    cfg = DataConfig(paths=[str(tmp_path / "sim")], eval_dirs=[str(tmp_path / "sim")], image_size=8,
                     cache_dir=str(tmp_path / "cache"))
    train = dataset_from_config(cfg, "train")
    held_out = dataset_from_config(cfg, "eval")
    assert train.root != held_out.root and train.root.parent == tmp_path / "cache"
    assert train.lengths == held_out.lengths == [5]
    run = dataset_from_config(cfg, "train", work_dir=tmp_path / "run")
    assert run.root == train.root and run.cache_dir == tmp_path / "run"
    with pytest.raises(DataError, match=r"data.eval_dirs"):
        dataset_from_config(DataConfig(cache_dir=str(tmp_path / "cache")), "eval")
