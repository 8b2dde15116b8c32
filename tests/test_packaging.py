"""Packaging: the wheel carries the Hydra configs (``egg_agent/conf``), the sim's MJCF and the CLI, and the
configs are found through the imported package, so an installed wheel works from any directory."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.conftest import ROOT

CONF = ROOT / "egg_agent" / "conf"


def _pip_wheel(out: Path, build_cfg: Path, *extra: str) -> subprocess.CompletedProcess:
    # DIST_EXTRA_CONFIG: setuptools' build/ and egg-info go to tmp, not into the checkout (a stale build/lib
    # there would also be packed into the wheel and could hide a missing package-data entry)
    env = dict(os.environ, DIST_EXTRA_CONFIG=str(build_cfg), PIP_DISABLE_PIP_VERSION_CHECK="1")
    return subprocess.run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "-w", str(out), *extra],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel . --no-deps`` with the venv's pip; without build isolation only if the isolated build fails
    (offline and no setuptools wheel to install into the isolated environment)."""
    tmp = tmp_path_factory.mktemp("wheel")
    cfg = tmp / "build.cfg"
    cfg.write_text(f"[build]\nbuild_base = {tmp / 'build'}\n[egg_info]\negg_base = {tmp}\n")
    tries = []
    for extra in ((), ("--no-build-isolation",)):
        out = tmp / ("dist-" + ("isolated" if not extra else "no-isolation"))
        proc = _pip_wheel(out, cfg, *extra)
        wheels = sorted(out.glob("egg_agent-*.whl"))
        if proc.returncode == 0 and len(wheels) == 1:
            return wheels[0]
        tries.append(f"pip wheel . --no-deps {' '.join(extra)}: exit {proc.returncode}\n{proc.stderr[-2000:]}")
    pytest.fail("could not build the wheel:\n" + "\n".join(tries), pytrace=False)


@pytest.fixture(scope="module")
def names(wheel) -> set[str]:
    with zipfile.ZipFile(wheel) as z:
        return set(z.namelist())


def test_wheel_has_every_config(wheel, names):
    assert "egg_agent/conf/config.yaml" in names
    source = sorted(p.relative_to(ROOT).as_posix() for p in CONF.rglob("*.yaml"))
    assert len(source) > 10 and "egg_agent/conf/experiment/smoke.yaml" in source
    missing = [p for p in source if p not in names]
    assert not missing, f"configs missing from {wheel.name} (pyproject's package-data?): {missing}"
    # nothing else under conf/ (a README, a .yml) is left behind either
    others = sorted(p.relative_to(ROOT).as_posix() for p in CONF.rglob("*")
                    if p.is_file() and p.suffix != ".yaml" and "__pycache__" not in p.parts)
    assert [p for p in others if p not in names] == []
    with zipfile.ZipFile(wheel) as z:
        assert z.read("egg_agent/conf/config.yaml") == (CONF / "config.yaml").read_bytes()


def test_wheel_has_sim_model_and_cli(wheel, names):
    assert "envs/egg.xml" in names
    assert {"egg_agent/cli.py", "egg_agent/__main__.py", "egg_agent/__init__.py"} <= names
    # the old top-level layout is gone: no conf/ beside the packages
    assert not [n for n in names if n.startswith("conf/")]
    entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    with zipfile.ZipFile(wheel) as z:
        assert "egg-agent = egg_agent.cli:main" in z.read(entry_points).decode()


def test_conf_dir_is_inside_the_imported_package(monkeypatch):
    import egg_agent
    from egg_agent.cli import conf_dir

    monkeypatch.delenv("EGG_AGENT_CONF", raising=False)
    pkg = Path(egg_agent.__file__).resolve().parent
    conf = conf_dir().resolve()
    assert conf == pkg / "conf" and conf.is_relative_to(pkg)
    assert (conf / "config.yaml").is_file() and (conf / "experiment" / "smoke.yaml").is_file()
    assert conf != ROOT / "conf"


UNPACKED_CHECK = """
import sys
from pathlib import Path
import egg_agent
from egg_agent.cli import conf_dir
from hydra import compose, initialize_config_dir
from egg_agent.config import register
pkg = Path(egg_agent.__file__).resolve().parent
assert pkg == Path(sys.argv[1]).resolve() / "egg_agent", (pkg, sys.argv[1])
assert conf_dir().resolve() == pkg / "conf", conf_dir()
register()
with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
    cfg = compose(config_name="config", overrides=["command=train", "+experiment=smoke"])
print("ok", cfg.name)
"""


def test_unpacked_wheel_finds_its_configs(wheel, tmp_path):
    """The wheel on its own (unpacked: a pure-Python wheel installs by unzipping), imported from an unrelated
    directory ahead of the editable checkout: ``conf_dir()`` is the wheel's and Hydra composes from it."""
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "EGG_AGENT_CONF"}
    env["PYTHONPATH"] = str(site)
    proc = subprocess.run([sys.executable, "-c", UNPACKED_CHECK, str(site)], cwd=work, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "ok smoke"
