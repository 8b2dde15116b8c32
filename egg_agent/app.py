"""The Hydra task function shared by every command: dispatch, summary.json, ``run dir:`` line."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from egg_agent.__main__ import COMMANDS, conf_dir
from egg_agent.atomic import write_json
from egg_agent.config import register, validate
from egg_agent.errors import EggError

register()


@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
def hydra_entry(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    try:
        validate(cfg)
        module = importlib.import_module(COMMANDS[cfg.command][0])
        summary = module.run(cfg, run_dir)
    except EggError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.stderr.flush()
        raise SystemExit(2) from None
    write_json(run_dir / "summary.json", summary)
    print(f"run dir: {run_dir}", flush=True)
