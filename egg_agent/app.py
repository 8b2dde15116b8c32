"""The Hydra task function shared by every command: dispatch, summary.json, ``run dir:`` line."""

from __future__ import annotations

import importlib
import platform
import sys
from importlib import metadata
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from egg_agent.__main__ import COMMANDS, conf_dir
from egg_agent.atomic import write_json
from egg_agent.config import register, validate
from egg_agent.errors import EggError

register()

#: distributions whose versions every summary.json records: the sim's outcomes (and so every success
#: figure) depend on the MuJoCo version; the learning figures on torch's
VERSIONED = ("egg_agent", "mujoco", "dm-control", "torch", "torchrl", "tensordict", "numpy", "opencv-python-headless",
             "hydra-core")


def package_versions() -> dict[str, str | None]:
    """``{"python": ..., <distribution>: version or None if not installed}`` for :data:`VERSIONED`."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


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
    summary.setdefault("versions", package_versions())
    write_json(run_dir / "summary.json", summary)
    print(f"run dir: {run_dir}", flush=True)
