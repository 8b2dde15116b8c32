"""Loggers (torchrl's CSV / TensorBoard loggers) and progress bars shared by the commands."""

from __future__ import annotations

import sys
from pathlib import Path

from tqdm.auto import tqdm


def make_logger(kind: str, run_dir: Path, name: str):
    """A torchrl logger writing under ``<run dir>/logs`` (``kind`` is ``csv`` or ``tensorboard``)."""
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(run_dir / "logs"), experiment_name=name)


def progress(total: int, desc: str, enabled: bool = True, **kw):
    return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, dynamic_ncols=True, leave=False, **kw)


def note(msg: str) -> None:
    """A one-line note for the user (stderr, so stdout ends with ``run dir: ...``)."""
    print(msg, file=sys.stderr, flush=True)
