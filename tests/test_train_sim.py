"""Training on sim demos with no data given: the demo set is collected once (shared), then CAE -> features ->
MTRNN run on it; the CAE grid PNGs are written and the same command reuses the demo set."""

from __future__ import annotations

import json

import cv2
import pytest

pytestmark = pytest.mark.slow

ARGS = ["train", "env=fast", "collect.trials=1", "collect.ingredients=[plain]", "collect.heats=[190]",
        "collect.progress=false", "train.cae_epochs=1", "train.mtrnn_epochs=3", "train.progress=false",
        "env.image_size=32", "data.image_size=32", "model.cae.image_size=32"]


def test_train_on_auto_collected_demos(cli, tmp_path):
    r = cli(*ARGS)
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["stages"] == ["cae", "features", "mtrnn"] and s["epochs"] == {"cae": 1, "mtrnn": 3}
    assert s["io_dim"] == 68 and s["episodes"] == 1
    assert set(s["final_loss"]["cae"]) == {"whole", "trimmed"}
    for view in ("whole", "trimmed"):
        img = cv2.imread(str(r.run_dir / f"cae_{view}.png"))
        assert img is not None and img.shape[0] == 2 * 32 and img.std() > 1.0  # inputs above reconstructions
    demos = list((tmp_path / "outputs" / "datasets").glob("demos-*"))
    assert len(demos) == 1 and (demos[0] / "meta.json").is_file()
    # reuses the demo set; CAE batches of N-1 frames leave a last batch of one frame, which the latent
    # batch norm cannot train on: it is merged into the batch before
    frames = s["steps"]
    again = cli(*ARGS, "seed=1", f"train.cae_batch_size={frames - 1}")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "1 episodes" in again.stderr and len(list((tmp_path / "outputs" / "datasets").glob("demos-*"))) == 1
    # train.phase_weights: the demos' expert phases weigh the steps (the same seed trains otherwise the same)
    weighted = cli(*ARGS, "+train.phase_weights={return:10.0,rim:0.0}")
    assert weighted.returncode == 0, weighted.stderr[-3000:]
    assert weighted.summary["final_loss"]["mtrnn"] != s["final_loss"]["mtrnn"]
    bad = cli(*ARGS, "+train.phase_weights={exit:2.0}")
    assert bad.returncode == 2 and "train.phase_weights" in bad.stderr.strip().splitlines()[-1]
    one = cli(*ARGS, f"train.cae_frame_stride={frames}")  # one frame per CAE epoch: a config error, no traceback
    assert one.returncode == 2 and "Traceback" not in one.stderr
    assert "train.cae_frame_stride" in one.stderr.strip().splitlines()[-1]


def test_cae_from_reuses_a_finished_runs_caes(cli, tmp_path):
    """``train.cae_from``: an ablation run starts from another run's trained CAEs (stage cae skipped, the
    same CAE weights, their epochs and loss history carried over) and trains only what it ablates."""
    import torch

    first = cli(*ARGS)
    assert first.returncode == 0, first.stderr[-3000:]
    abl = cli(*ARGS, f"train.cae_from={first.run_dir}", "model.attention=false", "seed=1")
    assert abl.returncode == 0, abl.stderr[-3000:]
    s = abl.summary
    assert "stage cae skipped" in abl.stderr and s["cae_from"].endswith("final.pt")
    assert s["epochs"] == {"cae": 1, "mtrnn": 3} and set(s["final_loss"]["cae"]) == {"whole", "trimmed"}
    a = torch.load(first.run_dir / "checkpoints" / "final.pt", weights_only=True)["model"]
    b = torch.load(abl.run_dir / "checkpoints" / "final.pt", weights_only=True)["model"]
    cae_keys = [k for k in a if k.startswith("caes.")]
    assert cae_keys and all(torch.equal(a[k], b[k]) for k in cae_keys)
    assert "mtrnn.cell.attention.linear.weight" in a and not any("attention" in k for k in b)  # the gate is gone
    bad = cli(*ARGS, f"train.cae_from={first.run_dir}", "model.cae.latent_norm=none")
    last = bad.stderr.strip().splitlines()[-1]
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "train.cae_from" in last and "latent_norm: batch there, none here" in last


def test_cae_stage_checkpoints_and_resumes(tmp_path):
    """``train.cae_checkpoint_every`` / ``cae_log_every``: the CAE stage writes ``last.pt`` on its own
    schedule, and a run killed inside the CAE stage resumes from there to the full epoch count."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import torch

    from tests.conftest import ROOT, SHARED, last_checkpoint_epoch, run_cli

    args = [*[a for a in ARGS if not a.startswith("train.cae_epochs")], "train.cae_epochs=40",
            "train.cae_checkpoint_every=4", "train.cae_log_every=1", "train.checkpoint_every=1000"]
    env = dict(os.environ, EGG_AGENT_SHARED=str(SHARED), PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "egg_agent", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir, epoch, deadline = None, 0, time.time() + 300
    while time.time() < deadline and proc.poll() is None and not epoch:
        run_dir, epoch = last_checkpoint_epoch(tmp_path, "cae")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert run_dir is not None and epoch % 4 == 0 and 0 < epoch < 40
    resumed = run_cli(*args, f"train.resume={run_dir}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from" in resumed.stderr
    s = resumed.summary
    assert s["epochs"]["cae"] == 40
    hist = json.loads(torch.load(resumed.run_dir / "checkpoints" / "final.pt", weights_only=True)["history"])
    assert len(hist["cae"]["whole"]) == 40  # one entry per CAE epoch, before and after the kill
