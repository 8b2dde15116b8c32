"""The held-out gap of ``+experiment=real_logs``: sensor values of a held-out log outside the training log's
min-max range (``data.out_of_range``).

The paper's held-out log ``test_normal_4_1`` normalises (with the training log's statistics) to about +-2 in
torque and tactile -- 47% of its tactile values lie outside the training range -- where the MTRNN's tanh
outputs cannot follow and which it never saw as inputs. ``data.out_of_range=clip`` (the ``real_logs``
experiment's setting; "keep" elsewhere) clamps them to the training range, i.e. the normalised values to the
target interval, and the held-out dataset's notes name the file and how many values were clipped.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from egg_agent.cli import conf_dir
from egg_agent.config import register
from egg_agent.data import DataConfig, EggDataset, dataset_from_config, validate_data_config
from egg_agent.data.normalize import Normalizer
from egg_agent.data.real_log import SENSOR_FILE, read_real_log
from egg_agent.errors import ConfigError
from tests.conftest import require_paper_logs
from tests.fixtures.data_fixtures import write_log

TACTILE, TORQUE, JOINT = ("observation", "tactile"), ("observation", "joint_torque"), ("observation", "joint_angle")


def _rows(A) -> str:
    return "".join(" ".join(repr(float(x)) for x in r) + " \n" for r in A)


def _logs(tmp_path):
    """A training log (12 steps) and a held-out log (10 steps) made of the training log's own rows, with
    three values pushed out of the training range: tactile above it (step 3), torque below it (step 5),
    a joint angle above it (step 7, hence also step 6's action)."""
    train, held = tmp_path / "train_log", tmp_path / "held_log"
    S = write_log(train, T=12, seed=0, images=False, features=False)["sensor"]  # 13 sensor rows
    write_log(held, T=10, seed=1, images=False, features=False)  # image lists of 10 rows
    H = S[:11].copy()  # 11 sensor rows: inside the training range everywhere
    H[3, 14] = S[:12, 14].max() + 100.0
    H[5, 8] = S[:12, 8].min() - 10.0
    H[7, 0] = S[:, 0].max() + 1.0  # motor's range covers the joint angles and the actions (all 13 rows)
    (held / SENSOR_FILE).write_text(_rows(H))
    return train, held, S, H


def test_held_out_values_outside_the_training_range_are_clipped_and_noted(tmp_path):
    train, held, S, H = _logs(tmp_path)
    cfg = DataConfig(paths=[str(train)], eval_dirs=[str(held)], cache_dir=str(tmp_path / "cache"))
    norm = dataset_from_config(cfg, "train").fit_normalizer(cfg.norm, save=False)

    kept = dataset_from_config(cfg, "eval")  # the default: "keep"
    assert kept.clip_range is None and not any("out_of_range" in n for n in kept.notes)
    td = kept.load_episode(0)
    assert float(td.get(TACTILE)[3, 0]) == pytest.approx(H[3, 14])
    assert float(norm.normalize("tactile", td.get(TACTILE)).max()) > 0.85  # beyond the target interval

    cfg.out_of_range = "clip"
    clipped = dataset_from_config(cfg, "eval")
    assert clipped.root != kept.root and (kept.root / "meta.json").is_file()  # both kept apart, side by side
    (note,) = [n for n in clipped.notes if "out_of_range=clip" in n]
    assert str(held.resolve() / SENSOR_FILE) in note
    for part in ("joint angles 1/70", "actions 1/70", "torque 1/70", "tactile 1/40"):
        assert part in note, note

    td = clipped.load_episode(0)
    lo_hi = {"motor": (-0.9, 0.9), "torque": (-0.9, 0.9), "tactile": (-0.85, 0.85)}
    for key, m, cols, rows in ((JOINT, "motor", slice(0, 7), slice(0, 10)), ("action", "motor", slice(0, 7), slice(1, 11)),
                               (TORQUE, "torque", slice(7, 14), slice(0, 10)), (TACTILE, "tactile", slice(14, 18), slice(0, 10))):
        mn, mx = (t.numpy() for t in norm.stats[m])
        want = np.clip(H[rows, cols].astype(np.float32), mn, mx)
        np.testing.assert_array_equal(td.get(key).numpy(), want)  # clamped, the rest bit-identical
        y = norm.normalize(m, td.get(key))
        assert float(y.min()) >= lo_hi[m][0] - 1e-6 and float(y.max()) <= lo_hi[m][1] + 1e-6
    # every reader sees the clipped values: the padded episodes the trainer reads, a reopened dataset
    padded, _ = EggDataset(clipped.root, cache_dir=tmp_path / "run").padded_episodes()
    assert torch.equal(padded.get(TACTILE)[0], td.get(TACTILE))


def test_normalize_clip_is_the_target_interval_and_the_default_map_stays_affine():
    norm = Normalizer({"tactile": (torch.tensor([-10.0, 0.0]), torch.tensor([10.0, 0.0]))}, {"tactile": (-0.85, 0.85)})
    x = torch.tensor([[-30.0, 5.0], [0.0, -5.0], [30.0, 0.0]])
    assert torch.allclose(norm.normalize("tactile", x), torch.tensor([[-2.55, 0.0], [0.0, 0.0], [2.55, 0.0]]))
    assert torch.allclose(norm.normalize("tactile", x, clip=True), torch.tensor([[-0.85, 0.0], [0.0, 0.0], [0.85, 0.0]]))
    assert torch.allclose(norm.normalize("tactile", norm.clip_raw("tactile", x)), norm.normalize("tactile", x, clip=True))
    assert norm.outside("tactile", x).tolist() == [[True, True], [False, True], [True, False]]


def test_out_of_range_setting_is_checked():
    with pytest.raises(ConfigError, match=r"data\.out_of_range"):
        validate_data_config(DataConfig(out_of_range="drop"))
    with pytest.raises(ConfigError, match=r"data\.out_of_range=clip.*data\.paths"):
        dataset_from_config(DataConfig(eval_dirs=["/nonexistent"], out_of_range="clip"), "eval")


def test_only_real_logs_clips():
    register()
    for p in sorted((conf_dir() / "experiment").glob("*.yaml")):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose(config_name="config", overrides=["command=train", f"+experiment={p.stem}"])
        GlobalHydra.instance().clear()
        assert cfg.data.out_of_range == ("clip" if p.stem == "real_logs" else "keep"), p.stem


def test_paper_held_out_log_is_clipped_to_the_training_range(tmp_path):
    logs = require_paper_logs()
    cfg = DataConfig(paths=[str(logs / "train_normal_4_1")], eval_dirs=[str(logs / "test_normal_4_1")],
                     cache_dir=str(tmp_path / "cache"), out_of_range="clip")
    norm = dataset_from_config(cfg, "train").fit_normalizer(cfg.norm, save=False)
    held = dataset_from_config(cfg, "eval")
    (note,) = [n for n in held.notes if "out_of_range=clip" in n]
    assert str((logs / "test_normal_4_1" / SENSOR_FILE).resolve()) in note
    # the counts, recomputed from the log itself with the training statistics
    raw, _, _ = read_real_log(logs / "test_normal_4_1")
    for key, m, label in ((TORQUE, "torque", "torque"), (TACTILE, "tactile", "tactile"), (JOINT, "motor", "joint angles")):
        n = int(norm.outside(m, raw.get(key)).sum())
        assert f"{label} {n}/{raw.get(key).numel()} " in note
    assert int(norm.outside("tactile", raw.get(TACTILE)).sum()) > 0.4 * raw.get(TACTILE).numel()
    assert "lie outside what the model was trained on" in note
    td = held.load_episode(0)
    for key, m, (lo, hi) in ((TORQUE, "torque", (-0.9, 0.9)), (TACTILE, "tactile", (-0.85, 0.85))):
        before = norm.normalize(m, raw.get(key))
        after = norm.normalize(m, td.get(key))
        assert float(before.abs().max()) > 1.5  # about +-2 as they come
        assert float(after.min()) >= lo - 1e-6 and float(after.max()) <= hi + 1e-6
        inside = ~norm.outside(m, raw.get(key))
        assert torch.equal(td.get(key)[inside], raw.get(key)[inside])


def test_real_logs_run_scores_the_clipped_held_out_log(cli):
    """Through the train command: the held-out "hold" errors are those of the clipped, normalised log."""
    logs = require_paper_logs()
    r = cli("train", "+experiment=real_logs", "train.mtrnn_epochs=5", "train.log_every=5", "train.progress=false")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "out_of_range=clip" in r.stderr and "tactile 915/1960" in r.stderr
    ns = r.summary["next_step_mse"]["eval"]
    from egg_agent.training import checkpoint as ckpt_io

    norm = Normalizer.from_state_dict(ckpt_io.load(r.run_dir / "checkpoints" / "final.pt")["normalizer"])
    td, _, _ = read_real_log(logs / "test_normal_4_1")
    for m, key in (("torque", TORQUE), ("tactile", TACTILE)):
        y = norm.normalize(m, td.get(key).float(), clip=True)
        assert ns["hold"][m] == pytest.approx(float((y[:-1] - y[1:]).pow(2).mean()), rel=1e-4)
        y_raw = norm.normalize(m, td.get(key).float())
        assert ns["hold"][m] < float((y_raw[:-1] - y_raw[1:]).pow(2).mean())
    q = norm.normalize("motor", td.get(JOINT).float(), clip=True)
    act = norm.normalize("motor", td.get("action").float(), clip=True)
    assert ns["hold"]["motor"] == pytest.approx(float((q[:-1] - act[:-1]).pow(2).mean()), rel=1e-4)
    # the model's predictions are tanh-bounded, the clipped targets inside the target interval
    assert ns["model"]["tactile"] < (0.85 + 1.0) ** 2 and ns["model"]["torque"] < (0.9 + 1.0) ** 2
