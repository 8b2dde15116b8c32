"""Helpers shared by the evaluation/report tests: a tiny checkpoint built from an EggModel + Normalizer and
env overrides that make an episode last a fraction of a second. (Also a quick unit test of the table.)"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import torch

#: a tiny sim: few particles, small camera, short episodes
TINY_ENV = ["env.n_particles=12", "env.time_limit_steps=6", "env.render_height=48", "env.render_width=48",
            "env.min_steps_before_home_end=2"]
TINY_EVAL = ["eval.ingredients=[plain,corn]", "eval.heats=[180,190]", "eval.trials=2", "eval.progress=false",
             "eval.chunk_steps=16"]


def compose_train(*overrides):
    """The ``train`` command's composed config (the package's Hydra configs, structured schema registered)."""
    return compose_command("train", *overrides)


def compose_command(command: str, *overrides):
    """``command``'s composed config (the package's Hydra configs, structured schema registered)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from egg_agent.cli import conf_dir
    from egg_agent.config import register

    register()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"command={command}", *overrides])
    GlobalHydra.instance().clear()
    return cfg


def tiny_model_config(attention: bool = True, fixed_attention: float = 1.0):
    from egg_agent.policy.config import CAEConfig, ModelConfig, MTRNNConfig

    return ModelConfig(cae=CAEConfig(image_size=32, channels=[4, 8, 8], fc_hidden=16), mtrnn=MTRNNConfig(cf_size=8, cs_size=3),
                       attention=attention, fixed_attention=fixed_attention)


def tiny_checkpoint(path: Path, attention: bool = True, name: str = "tiny", seed: int = 0,
                    stage: str = "done", epoch: int = 0, done_stages=("cae", "features", "mtrnn"),
                    fixed_attention: float = 1.0) -> Path:
    """A checkpoint in the train command's format (egg_agent.training.checkpoint.save) with an untrained model whose
    normaliser covers the arm's home pose; ``stage`` / ``epoch`` / ``done_stages`` as the trainer writes them."""
    from egg_agent.data.normalize import DEFAULT_RANGES, Normalizer
    from egg_agent.policy.model import build_model
    from egg_agent.training import checkpoint as ckpt_io
    from envs import EnvConfig

    torch.manual_seed(seed)
    cfg = tiny_model_config(attention, fixed_attention)
    model = build_model(cfg)
    home = torch.tensor(EnvConfig().home_qpos, dtype=torch.float32)
    norm = Normalizer({"motor": (home - 0.4, home + 0.4), "torque": (-torch.full((7,), 10.0), torch.full((7,), 10.0)),
                       "tactile": (torch.zeros(4), torch.full((4,), 2.0))}, DEFAULT_RANGES)
    conf = {"name": name, "seed": seed, "model": asdict(cfg)}
    return ckpt_io.save(Path(path), stage=stage, epoch=epoch, done_stages=list(done_stages),
                        model=model.state_dict(), normalizer=norm.state_dict(), config=json.dumps(conf),
                        history=json.dumps({}), epochs=json.dumps({}))


def test_table_counts_and_reasons():
    from egg_agent.analysis.tables import success_table

    recs = [
        {"ingredient": "plain", "heat": 180, "success": True, "reasons": []},
        {"ingredient": "plain", "heat": 180, "success": False, "reasons": ["block"]},
        {"ingredient": "corn", "heat": 190, "success": False, "reasons": ["block", "burn"]},
        {"ingredient": "corn", "heat": 190, "success": False, "reasons": ["block"]},
    ]
    t = success_table(recs, "t")
    total = t["rows"][-1]["cells"]["total"]
    assert (total["success"], total["trials"]) == (1, 4)
    assert total["failures"] == {"block": 3, "burn": 1}
    assert "1/2 (block)" in t["markdown"] and "0/2 (block x2, burn)" in t["markdown"]
    assert t["rows"][0]["cells"]["corn"]["trials"] == 0  # no corn at 180
