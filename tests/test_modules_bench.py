"""The model benchmarks run at tiny sizes and return the documented fields (figures are not asserted)."""

import pytest

from egg_agent.analysis import bench as bench_model
from egg_agent.policy.config import CAEConfig, ModelConfig, MTRNNConfig

SMALL = ModelConfig(cae=CAEConfig(image_size=16, fc_hidden=8), mtrnn=MTRNNConfig(cf_size=6, cs_size=3))


def test_policy_step_and_epoch_benchmarks():
    step = bench_model.policy_step_ms(SMALL, steps=5, warmup=1)
    assert {"median", "p90", "weights_read_mb", "threads"} <= set(step) and step["median"] > 0
    ep = bench_model.mtrnn_epoch_s(episodes=3, steps=6, cfg=SMALL, repeats=1)
    assert {"ours", "plain", "plain_1thread", "speedup", "loss_diff", "kernel"} <= set(ep)
    assert ep["loss_diff"] < 1e-5 and ep["grad_max_abs_diff"] < 1e-5


@pytest.mark.slow
def test_peak_rss_of_checkpoint_process(tmp_path):
    ckpt = bench_model.write_dummy_checkpoint(tmp_path / "ckpt.pt", SMALL)
    out = bench_model.policy_peak_rss_mb(ckpt, steps=3)
    assert out["steps"] == 3 and 50 < out["peak_rss_mb"] < 2000
