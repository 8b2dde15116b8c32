"""Shared fixtures: the repo root, the shared/ folder with the real logs, a CLI runner (real subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("EGG_AGENT_SHARED", ROOT.parent / "shared"))
REAL_LOGS = SHARED / "real_logs"


class CLIResult:
    def __init__(self, proc: subprocess.CompletedProcess):
        self.proc = proc
        self.returncode = proc.returncode
        self.stdout = proc.stdout
        self.stderr = proc.stderr

    @property
    def run_dir(self) -> Path:
        last = self.stdout.strip().splitlines()[-1]
        assert last.startswith("run dir: "), f"last stdout line is {last!r}\nstderr:\n{self.stderr[-3000:]}"
        return Path(last[len("run dir: "):])

    @property
    def summary(self) -> dict:
        return json.loads((self.run_dir / "summary.json").read_text())


def run_cli(*args: str, cwd: Path, timeout: float = 600, env: dict | None = None) -> CLIResult:
    """``python -m egg_agent ARGS`` in a real subprocess (the way a user runs it)."""
    e = dict(os.environ)
    e.setdefault("EGG_AGENT_SHARED", str(SHARED))
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.update(env or {})
    proc = subprocess.run([sys.executable, "-m", "egg_agent", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=e)
    return CLIResult(proc)


@pytest.fixture
def cli(tmp_path):
    def _run(*args, **kw):
        kw.setdefault("cwd", tmp_path)
        return run_cli(*args, **kw)

    return _run


@pytest.fixture
def one_torch_thread():
    """Run a test with one torch intra-op thread, restoring the previous count afterwards."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


#: the paper's two logs in shared/real_logs (../shared next to the repo, or $EGG_AGENT_SHARED)
PAPER_LOGS = ("train_normal_4_1", "test_normal_4_1")
#: set to 1 to skip (not fail) the tests that need the paper's logs where shared/ is missing
ALLOW_NO_SHARED = "EGG_AGENT_ALLOW_NO_SHARED"


def have_paper_logs() -> bool:
    return all((REAL_LOGS / name / "sensor_combine_2_5Hz.txt").is_file() for name in PAPER_LOGS)


def require_paper_logs() -> Path:
    """The folder holding the paper's logs. Missing, the test fails (a silently skipped check looks like a
    passed one) unless ``EGG_AGENT_ALLOW_NO_SHARED=1``."""
    if not have_paper_logs():
        msg = (f"the paper's real logs ({', '.join(PAPER_LOGS)}) are not in {REAL_LOGS}: put the shared/ folder "
               f"next to the repo or point EGG_AGENT_SHARED at it")
        if os.environ.get(ALLOW_NO_SHARED) == "1":
            pytest.skip(f"{msg} ({ALLOW_NO_SHARED}=1)")
        pytest.fail(f"{msg}; or set {ALLOW_NO_SHARED}=1 to skip the tests that need them", pytrace=False)
    return REAL_LOGS


@pytest.fixture
def real_logs() -> Path:
    return require_paper_logs()


@pytest.fixture
def paper_logs() -> Path:
    return require_paper_logs()


def last_checkpoint_epoch(run_root: Path, stage: str) -> tuple[Path | None, int]:
    """(run dir, epoch) of a ``last.pt`` under ``run_root/outputs/train/*`` written inside ``stage`` (epoch > 0),
    else (None, 0): what the kill/resume tests poll for."""
    import torch

    for p in run_root.glob("outputs/train/*/checkpoints/last.pt"):
        try:
            ck = torch.load(p, weights_only=True)
        except Exception:  # noqa: BLE001 - being replaced right now
            continue
        if ck["stage"] == stage and ck["epoch"] > 0:
            return p.parents[1], int(ck["epoch"])
    return None, 0
