"""``python -m egg_agent bench`` at tiny sizes: bench.json has the contract's fields and bench.md a table."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.slow


def test_bench_writes_json_and_markdown(cli):
    r = cli("bench", "bench.policy_steps=5", "bench.rss_steps=5", "bench.mtrnn_episodes=2", "bench.mtrnn_steps=12",
            "bench.mtrnn_epochs=1", "bench.sim=true", "bench.sim_steps=4", "model.cae.image_size=32",
            "model.cae.fc_hidden=64", "bench.cae_image_size=32", "bench.cae_batch=4", "bench.cae_steps=1",
            "bench.mtrnn_builds=['-DLB=4']",
            "bench.by_policy.episodes=2", "bench.by_policy.steps=12", "bench.by_policy.epochs=1",
            "bench.by_policy.policy_steps=3", "policy.act.hidden_dim=32", "policy.bc_rnn.hidden_size=32")
    assert r.returncode == 0, r.stderr[-3000:]
    b = json.loads((r.run_dir / "bench.json").read_text())
    assert b["policy_step_ms"]["median"] > 0 and b["policy_step_ms"]["p90"] >= b["policy_step_ms"]["median"]
    assert b["mtrnn_epoch_s"]["ours"] > 0 and b["mtrnn_epoch_s"]["plain"] > 0
    assert b["mtrnn_epoch_s"]["loss_diff"] < 1e-5
    assert b["policy_peak_rss_mb"]["peak_rss_mb"] > 50
    assert b["sim_episode_s"] > 0 and b["sim"]["steps"] == 4
    assert {"cpu", "cores", "torch_threads", "cpu_flags"} <= set(b["machine"])
    assert isinstance(b["machine"]["cpu_flags"], list)
    e = b["mtrnn_epoch_s"]
    if e["kernel"] == "c":  # what built the kernel, and the extra build asked for, measured in the same run
        assert e["build"]["compiler"] and e["build"]["lanes"] in (4, 8, 16) and "-O3" in e["build"]["flags"]
        extra = e["by_build"]["-DLB=4"]
        assert extra["build"]["lanes"] == 4 and extra["ours_1thread"] > 0 and extra["loss_diff"] < 1e-5
    assert e["ours_1thread"] > 0 and e["speedup"] > 0
    assert b["cae_frames_per_s"] == b["cae_train"]["frames_per_s"] > 0
    assert b["cae_train"]["image_size"] == 32 and b["cae_train"]["frames_per_s_loop_adam"] > 0
    assert set(b["by_policy"]) == {"mtrnn", "act", "bc_rnn"}
    assert all(r["train_peak_rss_mb"] > 50 and r["policy_step_ms"]["median"] > 0 for r in b["by_policy"].values())
    md = (r.run_dir / "bench.md").read_text()
    assert "| benchmark | measured | target |" in md and "MTRNN epoch" in md and "CAE training" in md and "| bc_rnn |" in md


def test_bench_rejects_a_bad_cae_size_in_one_line(cli):
    r = cli("bench", "bench.cae_image_size=30")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bench.cae_image_size" in r.stderr
