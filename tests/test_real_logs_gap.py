"""The held-out gap of ``+experiment=real_logs``: sensor values of a held-out log outside the training log's
min-max range (``data.out_of_range``).

The paper's held-out log ``test_normal_4_1`` normalises (with the training log's statistics) to about +-2 in
torque and tactile -- 47% of its tactile values lie outside the training range -- where the MTRNN's tanh
outputs cannot follow and which it never saw as inputs. ``data.out_of_range=clip`` (the ``real_logs``
experiment's setting; "keep" elsewhere) clamps them to the training range, i.e. the normalised values to the
target interval, and the held-out dataset's notes name the file and how many values were clipped; a policy
trained so clamps its sensor inputs at deployment too. The remedies ``real_logs_robust`` was chosen with
(docs/results.md, "Real logs: the held-out gap"): ``train.val_fraction`` (early stopping on the end of the
training log, never trained on), ``train.input_noise_by_modality``, ``train.weight_decay``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egg_agent.cli import conf_dir
from egg_agent.data import DataConfig, EggDataset, dataset_from_config, validate_data_config
from egg_agent.data.normalize import Normalizer
from egg_agent.data.real_log import SENSOR_FILE, read_real_log
from egg_agent.errors import ConfigError
from tests.conftest import require_paper_logs
from tests.fixtures.data_fixtures import write_log
from tests.helpers import compose_train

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


CLIPPED_RUNGS = ("dagger_cpu", "dagger_select_cpu", "select_cpu", "dart_cpu", "dart_hold_cpu", "image_weight_cpu",
                 "exit_weight_cpu", "demos96_cpu",
                 "exit_flag_cpu", "exit_relabel_cpu", "exit_relabel2_cpu", "exit_relabel_noraw_cpu", "bc_rnn_exit_cpu",
                 "exit_flag_time_cpu", "exit_relabel_time_cpu", "dagger_exit_time_cpu", "bc_rnn_exit_time_cpu",
                 "dagger_exit_sync_cpu", "act_exit_time_cpu", "bc_rnn_exit_hold_cpu",
                 "bc_rnn_exit_deadline_cpu", "quickstart_bc_rnn_exit_hold", "quickstart_bc_rnn_exit_deadline")


def test_only_real_logs_and_the_clipped_rungs_clip():
    """The real logs (their held-out log), dagger_cpu and issue 18's rungs on its clipped MTRNN stage clip;
    the paper's recipes and the other experiments keep."""
    for p in sorted((conf_dir() / "experiment").glob("*.yaml")):
        cfg = compose_train(f"+experiment={p.stem}")
        clips = p.stem.startswith("real_logs") or p.stem in CLIPPED_RUNGS
        assert cfg.data.out_of_range == ("clip" if clips else "keep"), p.stem
        new_keys = (cfg.train.val_fraction, dict(cfg.train.input_noise_by_modality), cfg.train.weight_decay)
        assert new_keys == (0.0, {}, 0.0), p.stem  # off everywhere (real_logs_robust was chosen with them)


def test_real_logs_robust_is_real_logs_with_the_chosen_recipe():
    base, robust = compose_train("+experiment=real_logs"), compose_train("+experiment=real_logs_robust")
    assert dict(robust.model.feedback) == {"motor": 0.0, "torque": 0.0, "tactile": 0.0, "image": 0.0}
    assert (robust.model.mtrnn.tau_cf, robust.train.lr, robust.train.mtrnn_epochs) == (1.0, 0.001, 3000)
    assert dict(base.model.feedback) == {"motor": 0.8, "torque": 0.6, "tactile": 0.6, "image": 0.6}
    assert (base.model.mtrnn.tau_cf, base.train.lr, base.train.mtrnn_epochs) == (5.0, 0.01, 30000)
    for key in ("paths", "eval_dirs", "slice_len", "batch_episodes", "out_of_range"):
        assert robust.data[key] == base.data[key], key


def test_new_training_keys_are_checked():
    from egg_agent.config import validate

    for override, field in (("+train.input_noise_by_modality={gripper:0.1}", "train.input_noise_by_modality"),
                            ("+train.input_noise_by_modality={torque:-0.1}", "train.input_noise_by_modality.torque"),
                            ("train.val_fraction=0.5", "train.val_fraction"),
                            ("train.val_every=0", "train.val_every"),
                            ("train.weight_decay=-1", "train.weight_decay")):
        with pytest.raises(ConfigError, match=rf"^{field}: expected"):
            validate(compose_train(override))


def _trainer(tmp_path, log, *overrides):
    """A Trainer on the log folder ``log``, as ``train`` builds it (no stage run yet)."""
    from egg_agent.policy.model import build_model
    from egg_agent.training.trainer import Trainer, make_model_config, open_data, seed_everything

    cfg = compose_train(f"data.paths=[{log}]", f"data.cache_dir={tmp_path / 'cache'}", "train.progress=false",
                   "train.log_every=1", *overrides)
    run_dir = tmp_path / "run"
    gen = seed_everything(int(cfg.seed))
    ds = open_data(cfg, "train", run_dir)
    model_cfg = make_model_config(cfg, ds)
    model = build_model(model_cfg)
    return Trainer(cfg, run_dir, ds, model, model_cfg, ds.fit_normalizer(cfg.data.norm, save=False), gen, None)


def test_input_noise_by_modality_perturbs_only_the_named_modalities(tmp_path, monkeypatch):
    """``train.input_noise_by_modality``: the MTRNN reads T[t] + sigma_m * N(0, 1) in training, sigma per
    modality (``train.input_noise`` for those not named), the targets clean; on the paper's training log."""
    import egg_agent.training.trainer as trainer_mod
    from egg_agent.policy.io import io_layout

    logs = require_paper_logs()
    tr = _trainer(tmp_path, logs / "train_normal_4_1", "train.mtrnn_epochs=1", "data.batch_episodes=1",
                  "+train.input_noise_by_modality={torque:0.5,image:0.2}")
    seen, loss = [], trainer_mod.mtrnn_loss

    def spy(mtrnn, t_seq, mask=None, impl="fast", inputs=None, weights=None, step_weights=None):
        seen.append((t_seq.clone(), inputs.clone()))
        return loss(mtrnn, t_seq, mask, impl=impl, inputs=inputs, weights=weights, step_weights=step_weights)

    monkeypatch.setattr(trainer_mod, "mtrnn_loss", spy)
    tr.stage_mtrnn()
    (target, inputs), = seen  # one episode, one batch
    noise = inputs - target
    want = {"image_whole": 0.2, "image_trimmed": 0.2, "torque": 0.5, "tactile": 0.0, "motor": 0.0}
    for m, a, b in io_layout(tr.model_cfg):
        sd = float(noise[..., a:b].std())
        if want[m] == 0:
            assert float(noise[..., a:b].abs().max()) == 0.0, m
        else:
            assert sd == pytest.approx(want[m], rel=0.1), m


def _tail_twins(tmp_path, n_val=10):
    """Two sensor-only logs of 40 steps that differ only in their last ``n_val`` steps (copies of other head
    rows in each, so the min-max normaliser -- fitted on the whole log -- is the same for both)."""
    out = []
    for k, src in enumerate((slice(0, n_val + 1), slice(10, 11 + n_val))):
        folder = tmp_path / f"log{k}"
        S = write_log(folder, T=40, seed=0, images=False, features=False)["sensor"]  # 41 sensor rows
        S[40 - n_val:] = S[src]
        (folder / SENSOR_FILE).write_text(_rows(S))
        out.append(folder)
    return out


def test_validation_window_is_never_trained_on_and_the_best_epoch_is_kept(tmp_path):
    """``train.val_fraction``: the last steps of every training episode are left out of the gradient steps
    (two logs that differ only there train identically), the validation curve is measured every
    ``train.val_every`` epochs, and the MTRNN ends with the weights of its lowest point."""
    runs = []
    for i, log in enumerate(_tail_twins(tmp_path)):
        tr = _trainer(tmp_path / f"t{i}", log, "train.mtrnn_epochs=6", "train.val_fraction=0.25", "train.val_every=2",
                      "train.lr=0.01")
        tr.stage_mtrnn()
        runs.append(tr)
    a, b = runs
    assert a.history["mtrnn"]["total"] == b.history["mtrnn"]["total"]  # bit-identical training
    assert a.history["validation"]["epoch"] == [2.0, 4.0, 6.0]
    assert a.history["validation"]["total"] != b.history["validation"]["total"]  # the window differs
    for tr in runs:
        curve, best = tr.history["validation"], tr.history["validation_best"]
        i = min(range(3), key=lambda j: curve["total"][j])
        assert best["epoch"] == [curve["epoch"][i]] and best["total"] == [curve["total"][i]]
        for k, v in tr.model.mtrnn.state_dict().items():
            assert torch.equal(v, tr.val_best[f"mtrnn.{k}"]), k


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


def test_validation_survives_a_resume(tmp_path):
    """A run resumed from a mid-stage checkpoint ends with the same validation curve, chosen epoch and
    weights as one never stopped (``val_best`` and the curve travel in the checkpoint)."""
    from egg_agent.training import checkpoint as ckpt_io
    from egg_agent.training.trainer import Trainer

    log = _tail_twins(tmp_path)[0]
    args = ("train.mtrnn_epochs=6", "train.val_fraction=0.25", "train.val_every=2", "train.checkpoint_every=4",
            "train.lr=0.01")
    full = _trainer(tmp_path / "full", log, *args)
    full.stage_mtrnn()
    ck = ckpt_io.load(tmp_path / "full" / "run" / "checkpoints" / "last.pt")  # epoch 4 of 6
    assert (ck["stage"], ck["epoch"]) == ("mtrnn", 4) and "val_best" in ck
    fresh = _trainer(tmp_path / "resumed", log, *args)
    fresh.model.load_state_dict(ck["model"])
    resumed = Trainer(fresh.cfg, fresh.run_dir, fresh.ds, fresh.model, fresh.model_cfg, fresh.norm, fresh.gen, ck)
    resumed.stage_mtrnn()
    assert resumed.history["validation"] == full.history["validation"]
    assert resumed.history["validation_best"] == full.history["validation_best"]
    for k, v in full.model.mtrnn.state_dict().items():
        assert torch.equal(resumed.model.mtrnn.state_dict()[k], v), k


def test_real_logs_robust_run_reports_its_validation_curve(cli):
    """Through the train command: ``train.val_fraction`` reports the curve, the hold errors on the same window
    and the epoch whose weights the run kept; the checkpoint carries them (a resumed run keeps them)."""
    require_paper_logs()
    r = cli("train", "+experiment=real_logs_robust", "train.mtrnn_epochs=4", "train.val_fraction=0.2",
            "train.val_every=2", "data.eval_dirs=[]", "train.progress=false")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "validation: the last 0.2 of every training episode (106 of 529 steps)" in r.stderr
    v = r.summary["validation"]
    assert v["fraction"] == 0.2 and v["curve"]["epoch"] == [2.0, 4.0]
    assert v["chosen"]["epoch"] in (2, 4) and v["chosen"]["total"] == min(v["curve"]["total"])
    assert set(v["hold"]) >= {"total", "motor", "torque", "tactile", "image"}
    assert "validation" not in r.summary["final_loss"]
    ck = torch.load(r.run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert {k[len("mtrnn."):] for k in ck["val_best"]} == {k[len("mtrnn."):] for k in ck["model"] if k.startswith("mtrnn.")}

    # deployed, the policy of a data.out_of_range=clip run reads its sensors as the held-out log was read
    from tensordict import TensorDict

    from egg_agent.policy.model import load_policy_checkpoint

    policy, _, _, norm = load_policy_checkpoint(ck, image_input="feature")
    mn, mx = (t.clone() for t in norm.stats["tactile"])
    mx[1] += 100.0 * (mx[1] - mn[1])  # far above the training range
    td = TensorDict({TACTILE: torch.stack([mn, mx]), TORQUE: torch.stack(list(norm.stats["torque"])),
                     JOINT: torch.stack(list(norm.stats["motor"]))}, batch_size=[2])
    y = policy[0][0](td).get(("normalized", "tactile"))
    assert torch.allclose(y[0], torch.full((4,), -0.85)) and float(y[1, 1]) == pytest.approx(0.85)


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
