"""Sensor faults at test time (``eval.faults``, egg_agent/rollout/faults.py; issue 20): each kind changes
exactly its modality over exactly [start, start + duration), noise is a function of the episode seed, the
wrapped policy reads the faulted inputs, the config errors name ``eval.faults[i].field``, and a real
closed-loop evaluation through the CLI (a smoke-trained policy, a gate variant trained with masked
modalities) keeps every command finite and in range under a non-finite fault, records the faults and
gives ``report`` its robustness table and the attention-vs-scene correlations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from egg_agent.errors import ConfigError
from egg_agent.policy.io import DROPPED_VALUE
from egg_agent.rollout.faults import (
    DEFAULT_REGION,
    Fault,
    FaultSchedule,
    apply_faults,
    fault_label,
    occlude,
    parse_faults,
)
from tests.helpers import tiny_model_config

LAYOUT = [("image_whole", 0, 20), ("image_trimmed", 20, 50), ("torque", 50, 57), ("tactile", 57, 61), ("motor", 61, 68)]
BLOCK = {m: (a, b) for m, a, b in LAYOUT}
STEPS = 20


def _seq(seed=0):
    return torch.rand(STEPS, 68, generator=torch.Generator().manual_seed(seed)) + 0.5  # no zeros, all distinct


@pytest.mark.parametrize("kind", ["zero", "freeze", "noise", "delay"])
@pytest.mark.parametrize("modality", ["image_trimmed", "torque", "motor"])
def test_each_kind_changes_exactly_its_modality_over_its_window(kind, modality):
    x = _seq()
    f = Fault(modality, kind, start=5, duration=6, std=0.3, delay=2)
    y = apply_faults(x, LAYOUT, [f], seed=7)
    a, b = BLOCK[modality]
    changed = (y != x)
    inside = torch.zeros_like(changed)
    inside[5:11, a:b] = True
    assert not changed[~inside].any()  # nothing else: other modalities, steps before and after
    assert changed[5:11, a:b].all()  # every element of the block on every step of the window
    blk = y[5:11, a:b]
    if kind == "zero":
        assert torch.all(blk == DROPPED_VALUE)
    elif kind == "freeze":
        assert torch.equal(blk, x[4, a:b].expand(6, -1))  # the last value before the fault
    elif kind == "delay":
        assert torch.equal(blk, x[3:9, a:b])  # the value of 2 steps earlier
    else:
        eps = (blk - x[5:11, a:b]) / 0.3
        assert 0.15 < float(eps.std()) < 3.0
        again = apply_faults(x, LAYOUT, [f], seed=7)
        other = apply_faults(x, LAYOUT, [f], seed=8)
        assert torch.equal(again, y) and not torch.equal(other, y)  # a function of the episode seed


def test_edge_cases_of_the_window_and_several_faults():
    x = _seq(1)
    # start 0, no duration: to the end; freeze at start 0 holds the first value; delay clamps to step 0
    y = apply_faults(x, LAYOUT, [Fault("tactile", "freeze"), Fault("torque", "delay", start=0, delay=3)], seed=0)
    a, b = BLOCK["tactile"]
    assert torch.equal(y[:, a:b], x[0, a:b].expand(STEPS, -1))
    a, b = BLOCK["torque"]
    assert torch.equal(y[:3, a:b], x[0, a:b].expand(3, -1)) and torch.equal(y[3:, a:b], x[:-3, a:b])
    # two faults at once on different modalities: each its own; the untouched ones unchanged
    y = apply_faults(x, LAYOUT, [Fault("image_whole", "zero", 2, 3), Fault("motor", "zero", 10, 1)], seed=0)
    assert torch.all(y[2:5, 0:20] == 0) and torch.all(y[10, 61:68] == 0)
    assert torch.equal(y[:, 20:61], x[:, 20:61]) and torch.equal(y[5:, 0:20], x[5:, 0:20])
    # step by step == whole sequence; occlude never touches T[t]
    s = FaultSchedule([Fault("torque", "noise", 1, 4, std=0.5), Fault("image_whole", "occlude")], LAYOUT)
    s.reset(3)
    stepped = torch.stack([s.inputs(x[t], t) for t in range(STEPS)])
    assert torch.equal(stepped, apply_faults(x, LAYOUT, [Fault("torque", "noise", 1, 4, std=0.5)], seed=3))


def test_occlude_masks_the_region_of_its_view_in_its_window():
    img = torch.full((3, 32, 32), 200, dtype=torch.uint8)
    out = occlude(img, DEFAULT_REGION)
    assert torch.all(out[:, 8:24, 8:24] == 0) and (out == 0).sum() == 3 * 16 * 16 and torch.all(img == 200)
    s = FaultSchedule([Fault("image_trimmed", "occlude", start=2, duration=2, region=(0.0, 0.5, 0.5, 1.0))], LAYOUT)
    views = {"whole": img, "trimmed": img}
    for t in range(5):
        got = s.frames(views, t)
        assert got["whole"] is img  # the other view is untouched
        if 2 <= t < 4:
            assert torch.all(got["trimmed"][:, :16, 16:] == 0) and torch.all(got["trimmed"][:, 16:, :] == 200)
        else:
            assert got["trimmed"] is img


def test_faulty_policy_reads_the_faulted_inputs():
    """The wrapped deployed policy feeds the MTRNN exactly apply_faults(T) (T[t] depends on the
    observations only), while the clean policy's T is untouched; the noise restarts at is_init."""
    from tensordict import TensorDict

    from egg_agent.data.normalize import DEFAULT_RANGES, Normalizer
    from egg_agent.policy.model import build_model, make_policy
    from egg_agent.rollout.faults import FaultyPolicy

    torch.manual_seed(0)
    cfg = tiny_model_config()
    model = build_model(cfg).eval()
    norm = Normalizer({"motor": (-torch.ones(7), torch.ones(7)), "torque": (-torch.ones(7), torch.ones(7)),
                       "tactile": (torch.zeros(4), torch.ones(4))}, DEFAULT_RANGES)
    faults = [Fault("torque", "noise", 2, 3, std=0.2), Fault("image_whole", "freeze", 1), Fault("motor", "zero", 4, 2)]
    g = torch.Generator().manual_seed(0)
    obs = [TensorDict({"observation": {"image": {"whole": torch.randint(0, 255, (3, 32, 32), dtype=torch.uint8, generator=g),
                                                 "trimmed": torch.randint(0, 255, (3, 32, 32), dtype=torch.uint8, generator=g)},
                                       "joint_angle": torch.rand(7, generator=g), "joint_torque": torch.rand(7, generator=g),
                                       "tactile": torch.rand(4, generator=g)},
                       "episode_info": {"seed": torch.tensor([11])}, "is_init": torch.tensor([t == 0])}, [])
           for t in range(8)]

    def run(policy):
        out = []
        with torch.no_grad():
            for td in obs:
                out.append(policy(td.clone()))
        return torch.stack([o.get(("mtrnn", "input")) for o in out]), torch.stack([o.get("action") for o in out])

    clean = make_policy(cfg, norm, model)
    T, act = run(clean)
    wrapped = FaultyPolicy(*make_policy(cfg, norm, model).module, faults, model.layout)
    Tf, actf = run(wrapped)
    torch.testing.assert_close(Tf, apply_faults(T, model.layout, faults, seed=11))
    assert torch.equal(act[:1], actf[:1]) and not torch.equal(act, actf)  # same until the first fault
    Tf2, _ = run(wrapped)  # a second episode (is_init at its step 0): the same faults, the same noise
    assert torch.equal(Tf, Tf2)


def test_fault_config_errors_name_the_entry_and_field():
    ok = parse_faults([{"modality": "torque", "kind": "zero", "start": 50}, {"modality": "image_whole", "kind": "occlude"}])
    assert ok[0] == Fault("torque", "zero", 50) and ok[1].region == DEFAULT_REGION
    assert fault_label(ok) == "torque:zero@50 + image_whole:occlude@0"
    cases = [
        ([{"modality": "force", "kind": "zero"}], r"^eval.faults\[0\].modality: expected one of image_whole\|image_trimmed\|torque"),
        ([{"modality": "torque", "kind": "zero"}, {"modality": "torque", "kind": "blur"}], r"^eval.faults\[1\].kind: expected one of zero\|"),
        ([{"modality": "torque", "kind": "zero", "start": -1}], r"^eval.faults\[0\].start: expected an integer step >= 0, got -1"),
        ([{"modality": "torque", "kind": "zero", "duration": 0}], r"^eval.faults\[0\].duration: expected an integer number"),
        ([{"modality": "torque", "kind": "noise"}], r"^eval.faults\[0\].std: expected a number > 0 for kind noise, got None"),
        ([{"modality": "torque", "kind": "noise", "std": -1.0}], r"^eval.faults\[0\].std: expected a number >= 0"),
        ([{"modality": "torque", "kind": "delay", "delay": 0}], r"^eval.faults\[0\].delay: expected an integer number of steps >= 1"),
        ([{"modality": "torque", "kind": "occlude"}], r"^eval.faults\[0\].modality: expected image_whole or image_trimmed for kind occlude"),
        ([{"modality": "image_whole", "kind": "occlude", "region": [0.5, 0.4, 0, 1]}], r"^eval.faults\[0\].region: expected \[row0"),
        ([{"modality": "torque", "kind": "zero", "when": 3}], r"^eval.faults\[0\].when: expected one of the keys"),
        ([7], r"^eval.faults\[0\]: expected a mapping"),
    ]
    for items, msg in cases:
        with pytest.raises(ConfigError, match=msg):
            parse_faults(items)
    assert parse_faults([{"modality": "motor", "kind": "noise", "std": math.inf}])[0].std == math.inf  # the guard's test


def test_fault_config_error_on_the_command_line_is_one_line(capsys):
    """The CLI's up-front composition + validation (egg_agent.cli.prevalidate, run before any work): one
    line on stderr, exit status 2."""
    from egg_agent.cli import prevalidate

    with pytest.raises(SystemExit) as exc:
        prevalidate("evaluate", ["eval.faults=[{modality:torque,kind:zero},{modality:tactile,kind:freeze,start:x}]"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip().splitlines() == ["error: eval.faults[1].start: expected an integer step >= 0, got 'x'"]


def _records(run_dir):
    return [json.loads(x) for x in (run_dir / "episodes.jsonl").read_text().splitlines()]


EVAL = ["env.n_particles=12", "env.time_limit_steps=8", "env.render_height=48", "env.render_width=48",
        "env.min_steps_before_home_end=2", "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1",
        "eval.progress=false", "eval.figures=false", "eval.arrays_per_condition=1"]


@pytest.mark.slow
def test_closed_loop_faults_through_the_cli(cli, real_logs, tmp_path):
    """A smoke policy with the per-modality gate, trained with masked modalities, evaluated through the CLI
    without and with a fault set (a non-finite noise, a huge noise, an occluded trimmed view, a zeroed
    torque): the guard keeps every sent command finite and inside the joint limits, the faults are in the
    summary and the records, the frames the policy saw are occluded in the fault's window, and ``report``
    builds the robustness table and the attention-vs-scene correlations."""
    from envs import make_egg_env

    tr = cli("train", "+experiment=smoke", "model.attention_kind=modality", "+train.modality_dropout={torque:0.5,tactile:0.5}",
             f"data.cache_dir={tmp_path / 'cache'}")
    assert tr.returncode == 0, tr.stderr[-3000:]
    assert "trains on the readable cell" in tr.stderr
    ev = cli("evaluate", f"eval.checkpoint={tr.run_dir}", *EVAL, "eval.scene_measures=true")
    assert ev.returncode == 0, ev.stderr[-3000:]
    base = "smoke@attention(modality)"  # a gate variant's runs are a row of their own
    assert ev.summary["faults"] == [] and ev.summary["experiment"] == base
    arr = np.load(ev.run_dir / _records(ev.run_dir)[0]["arrays"])
    rec = _records(ev.run_dir)[0]
    assert arr["pan_occlusion"].shape == arr["doneness"].shape == arr["raw"].shape == (rec["steps"], 1)
    assert arr["raw"][-1, 0] == rec["raw"]  # the outcome's raw count, per step
    assert (ev.run_dir / "attention_scene.json").is_file() is False  # figures off: no figure inputs written
    faults = ("eval.faults=[{modality:motor,kind:noise,std:inf,start:3},{modality:tactile,kind:noise,std:1e6},"
              "{modality:image_trimmed,kind:occlude,start:1,duration:2},{modality:torque,kind:zero,start:0}]")
    fv = cli("evaluate", f"eval.checkpoint={tr.run_dir}", *EVAL, faults, "eval.scene_measures=true")
    assert fv.returncode == 0, fv.stderr[-3000:]
    s = fv.summary
    assert [f["kind"] for f in s["faults"]] == ["noise", "noise", "occlude", "zero"] and s["faults"][0]["std"] == math.inf
    assert s["experiment"] == f"{base}@faults({s['faults_label']})" and s["commands_finite"]
    assert s["safety_events"]["nonfinite-action"] > 0  # the NaN prediction was caught
    lim = make_egg_env("plain", 190, seed=0).physics.joint_range()
    for rec in _records(fv.run_dir):
        assert rec["faults"] == s["faults"]
        a = np.load(fv.run_dir / rec["arrays"])
        cmd = a["command"]
        assert np.isfinite(cmd).all() and (cmd >= lim[:, 0] - 1e-6).all() and (cmd <= lim[:, 1] + 1e-6).all()
        assert not np.isfinite(a["input"][3:, 61:68]).all()  # the policy did read the non-finite motor input
        if "frames_trimmed" in a.files:
            fr, st = a["frames_trimmed"], list(a["frames_step"])
            h = fr.shape[-1]
            centre = fr[:, :, h // 4:3 * h // 4, h // 4:3 * h // 4]
            assert all(bool((centre[st.index(t)] == 0).all()) for t in (1, 2) if t in st)
            assert not (centre[st.index(0)] == 0).all() and not (centre[st.index(3)] == 0).all()
    rep = cli("report", f"report.path={tmp_path / 'outputs' / 'evaluate'}", "report.evaluate=false", "report.figures=true")
    assert rep.returncode == 0, rep.stderr[-3000:]
    rob = rep.summary["robustness"]
    assert rob["columns"] == ["no fault", s["faults_label"]] and set(rob["rows"]) == {base}
    cell = rob["rows"][base][s["faults_label"]]
    assert cell["success_mean"] == s["success_rate"] and cell["raw"] == pytest.approx(s["egg"]["raw"])
    md = (rep.run_dir / "report.md").read_text()
    assert "## Robustness under sensor faults" in md and "## Where the attention goes" in md
    assert set(rep.summary["attention_scene"]) == {base, s["experiment"]}
    assert any("attention vs the scene" in k for k in rep.summary["figures"])


def test_scene_measures_pan_occlusion_and_doneness():
    """``eval.scene_measures``: the pan's hidden fraction is 0 with the arm at home and grows as the scripted
    expert reaches over the pan; the doneness is the egg's mean; without the key the env has neither."""
    from egg_agent.rollout.episodes import TEST_BASE, EpisodeSpec
    from egg_agent.rollout.runner import make_rollout_env

    spec = [EpisodeSpec(0, "plain", 190.0, 0, TEST_BASE, "expert")]
    tiny = dict(n_particles=12, time_limit_steps=40, image_size=32)
    plain = make_rollout_env(spec, tiny)
    assert ("info", "pan_occlusion") not in plain.observation_spec.keys(True)
    plain.close()
    env = make_rollout_env(spec, tiny, scene_measures=True)
    td = env.reset()
    occ, done, raw = [float(td.get(("info", "pan_occlusion")))], [], []
    for _ in range(30):  # the expert reaches the pan after ~23 steps
        td = env.step(td.set("action", td.get(("actor", "action"))))["next"]
        occ.append(float(td.get(("info", "pan_occlusion"))))
        done.append(float(td.get(("info", "doneness"))))
        assert done[-1] == pytest.approx(env.base_env.inner.physics.mean_doneness(), abs=1e-6)
        raw.append(float(td.get(("info", "raw"))))
        assert raw[-1] == env.base_env.inner.physics.raw_mask().sum()
    env.close()
    assert raw[0] == 12 and raw[-1] <= raw[0]  # every particle raw at the start, in the pan
    assert occ[0] == 0.0 and 0.02 < max(occ) < 1.0 and all(0.0 <= o <= 1.0 for o in occ)
    assert done[-1] >= done[0] >= 0.0


def test_faulted_evaluation_is_its_own_column_of_the_robustness_table(tmp_path):
    """A faulted evaluation of a train run's checkpoint is not taken as that run's evaluation; the
    robustness table puts it under its fault label beside the run's no-fault one, seeds averaged."""
    from egg_agent.analysis.report import aggregate, evaluations_for, robustness, robustness_markdown
    from tests.helpers import compose_train, tiny_checkpoint

    cfg = compose_train("report.evaluate=false")
    runs, label = [], "torque:zero@0"
    for seed, (rate, raw, frate, fraw) in enumerate([(0.5, 2.0, 0.25, 4.0), (1.0, 0.0, 0.75, 1.0)]):
        train_dir = tmp_path / f"train{seed}"
        ck = tiny_checkpoint(train_dir / "checkpoints" / "final.pt", name="tiny", seed=seed)
        runs.append({"command": "train", "dir": train_dir, "name": "tiny", "seed": seed, "summary": {}})
        for tag, r, w, faults in (("plain", rate, raw, []), ("fault", frate, fraw, [{"modality": "torque", "kind": "zero"}])):
            summ = {"checkpoint": str(ck), "experiment": f"tiny@faults({label})" if faults else "tiny", "train_seed": seed,
                    "feedback_override": {}, "faults": faults, "success_rate": r,
                    "egg": {"mean_doneness": 0.9, "raw": w, "burnt": 0.0}}
            ev_dir = tmp_path / f"ev_{tag}{seed}"
            ev_dir.mkdir()
            recs = [{"ingredient": "plain", "heat": 190, "condition": "plain@190", "success": k < 4 * r,
                     "reasons": [] if k < 4 * r else ["raw"]} for k in range(4)]
            (ev_dir / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in recs))
            runs.append({"command": "evaluate", "dir": ev_dir, "name": "x", "seed": 0, "summary": summ})
    items = evaluations_for(cfg, runs, tmp_path)
    assert sorted((i["experiment"], i["seed"], i["train_dir"] is not None) for i in items) == [
        ("tiny", 0, True), ("tiny", 1, True), (f"tiny@faults({label})", 0, False), (f"tiny@faults({label})", 1, False)]
    table = robustness(aggregate(items))
    assert table["columns"] == ["no fault", label] and list(table["rows"]) == ["tiny"]
    plain, fault = table["rows"]["tiny"]["no fault"], table["rows"]["tiny"][label]
    assert (plain["success_mean"], plain["raw"], plain["seeds"]) == (0.75, 1.0, 2)
    assert (fault["success_mean"], fault["raw"]) == (0.5, 2.5)
    md = robustness_markdown(table)
    assert f"| policy | no fault | {label} |" in md and "| tiny | 75% ± 35 (0.90 / 1.0 / 0.0) | 50% ± 35 (0.90 / 2.5 / 0.0) |" in md
    assert robustness(aggregate([i for i in items if "@faults" not in i["experiment"]])) is None
