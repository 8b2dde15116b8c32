"""Training on the real robot logs: eval_mse and the trivial predictors' next-step error on the held-out log, checkpoints, resume after a kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import mujoco
import pytest
import torch

from egg_agent.data.normalize import Normalizer
from egg_agent.data.real_log import read_real_log
from egg_agent.training import checkpoint as ckpt_io
from tests.conftest import ROOT, SHARED, last_checkpoint_epoch

pytestmark = pytest.mark.slow


def test_real_logs_eval_mse(cli, real_logs):
    r = cli("train", "+experiment=real_logs", "train.mtrnn_epochs=30", "train.log_every=10", "train.progress=false")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    em = s["eval_mse"]
    assert set(em) == {"total", "motor", "torque", "tactile", "image"}
    assert all(isinstance(em[k], float) and em[k] >= 0 for k in em)
    # the versions the run used (the sim's outcomes depend on MuJoCo's)
    assert s["versions"]["mujoco"] == mujoco.__version__ and s["versions"]["torch"] == torch.__version__
    # the losses are logged per modality by torchrl's CSV logger
    logs = list((r.run_dir / "logs").rglob("mtrnn/motor.csv"))
    assert logs and len(logs[0].read_text().splitlines()) == 3

    # the model's next-step error beside the "hold" and "linear" predictors, on the training and held-out logs
    ns = s["next_step_mse"]
    assert set(ns) == {"train", "eval"} and ns["eval"]["model"] == em
    assert all(set(ns[w]) == {"model", "hold", "linear"} for w in ns)
    # recomputed here from the held-out log itself: targets T[t+1] are the next angles (the log's "action")
    # and torques, normalised with the run's min-max statistics
    norm = Normalizer.from_state_dict(ckpt_io.load(r.run_dir / "checkpoints" / "final.pt")["normalizer"])
    td, _, _ = read_real_log(real_logs / "test_normal_4_1")
    # data.out_of_range=clip (the real_logs experiment): held-out values clipped to the training range
    q = norm.normalize("motor", td.get(("observation", "joint_angle")).float(), clip=True)
    act = norm.normalize("motor", td.get("action").float(), clip=True)
    tq = norm.normalize("torque", td.get(("observation", "joint_torque")).float(), clip=True)
    linear = torch.cat([q[:1], 2 * q[1:-1] - q[:-2]])
    assert ns["eval"]["hold"]["motor"] == pytest.approx(float((q[:-1] - act[:-1]).pow(2).mean()), rel=1e-4)
    assert ns["eval"]["linear"]["motor"] == pytest.approx(float((linear - act[:-1]).pow(2).mean()), rel=1e-4)
    assert ns["eval"]["hold"]["torque"] == pytest.approx(float((tq[:-1] - tq[1:]).pow(2).mean()), rel=1e-4)


def test_sensor_only_model_reports_null_image(cli, real_logs):
    r = cli("train", "+experiment=smoke", "model.modalities=[torque,tactile,motor]",
            f"data.eval_dirs=[{real_logs / 'test_normal_4_1'}]")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["io_dim"] == 18 and s["eval_mse"]["image"] is None and s["eval_mse"]["motor"] > 0


def test_resume_after_kill_matches_uninterrupted(tmp_path, real_logs):
    args = ["train", "+experiment=smoke", "train.mtrnn_epochs=300", "train.checkpoint_every=20", "train.log_every=300"]
    env = dict(os.environ, EGG_AGENT_SHARED=str(SHARED), PYTHONPATH=str(ROOT))
    full_dir, killed_dir = tmp_path / "full", tmp_path / "killed"
    full_dir.mkdir(), killed_dir.mkdir()
    full = subprocess.run([sys.executable, "-m", "egg_agent", *args], cwd=full_dir, env=env, capture_output=True,
                          text=True, timeout=600)
    assert full.returncode == 0, full.stderr[-2000:]
    full_summary = json.loads((full_dir / full.stdout.strip().splitlines()[-1][len("run dir: "):] / "summary.json").read_text())

    proc = subprocess.Popen([sys.executable, "-m", "egg_agent", *args], cwd=killed_dir, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir, epoch = None, 0
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        run_dir, epoch = last_checkpoint_epoch(killed_dir, "mtrnn")
        if epoch > 0:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert run_dir is not None and 0 < epoch < 300
    assert not (run_dir / "summary.json").exists()

    resumed = subprocess.run([sys.executable, "-m", "egg_agent", *args, f"train.resume={run_dir}"], cwd=killed_dir,
                             env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming from" in resumed.stderr
    res_summary = json.loads((killed_dir / resumed.stdout.strip().splitlines()[-1][len("run dir: "):] / "summary.json").read_text())
    a, b = full_summary["final_loss"]["mtrnn"], res_summary["final_loss"]["mtrnn"]
    assert res_summary["epochs"]["mtrnn"] == 300
    for k in a:
        assert b[k] == pytest.approx(a[k], abs=1e-7), k


def test_cae_batches_never_end_on_a_single_frame():
    from egg_agent.training.trainer import cae_batches

    assert cae_batches(64, 32) == [(0, 32), (32, 64)]
    assert cae_batches(65, 32) == [(0, 32), (32, 65)]  # a lone last frame joins the batch before
    assert cae_batches(66, 32) == [(0, 32), (32, 64), (64, 66)]
    assert cae_batches(1, 32) == [(0, 1)] and cae_batches(20, 32) == [(0, 20)]
