"""``python -m egg_agent COMMAND [hydra overrides]``: the command line (docs/design.md, "Command line").

The subcommand is popped from ``sys.argv``; the rest goes to Hydra over the top-level ``conf/``. The
config is composed once up front (each value of a sweep too) so that a wrong type, an unknown key or an
out-of-range value fails before any work with one line on stderr and exit status 2.
"""

from __future__ import annotations

import importlib
import itertools
import os
import platform
import sys
from datetime import datetime
from importlib import metadata
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

os.environ.setdefault("MUJOCO_GL", "egl")

#: command -> (module with ``run(cfg, run_dir) -> summary dict``, one-line description)
COMMANDS = {
    "collect": ("egg_agent.commands.collect", "run the scripted expert in the sim and write a demo dataset"),
    "train": ("egg_agent.commands.train", "train the CAEs, then the MTRNN policy, on sim demos or real logs"),
    "evaluate": ("egg_agent.commands.evaluate", "closed-loop rollouts of a trained policy; success table"),
    "report": ("egg_agent.commands.report", "aggregate runs (multi-seed, ablations) into tables and figures"),
    "probe": ("egg_agent.commands.probe", "linear probes: do the policy's inputs carry the egg's doneness and the blade's place?"),
    "bench": ("egg_agent.commands.bench", "performance benchmarks; writes bench.json and a markdown table"),
    "demo": ("egg_agent.commands.demo", "the quickstart end to end: collect, train, evaluate policy/expert/random, report"),
}
#: the experiment a command runs when none is given
DEFAULT_EXPERIMENT = {"demo": "quickstart_bc_rnn_exit_deadline"}


def conf_dir() -> Path:
    """The Hydra configs shipped inside the package (``egg_agent/conf``); ``EGG_AGENT_CONF`` overrides."""
    env = os.environ.get("EGG_AGENT_CONF")
    return Path(env) if env else Path(__file__).resolve().parent / "conf"


def available_commands() -> dict:
    """Only the commands whose module is present are listed and accepted."""
    out = {}
    for name, (mod, doc) in COMMANDS.items():
        if importlib.util.find_spec(mod) is not None:
            out[name] = (mod, doc)
    return out


def usage(cmds) -> str:
    lines = ["usage: python -m egg_agent COMMAND [hydra overrides]", "", "commands:"]
    lines += [f"  {name:<10} {doc}" for name, (_, doc) in cmds.items()]
    lines += [
        "",
        "examples:",
        "  python -m egg_agent train +experiment=smoke",
        "  python -m egg_agent train -m +experiment=paper,no_attention seed=0,1,2",
        "  python -m egg_agent COMMAND --help      (Hydra's help: config groups and values)",
    ]
    return "\n".join(lines)


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _first_line(err: BaseException) -> str:
    msg = str(err).strip().splitlines()
    text = msg[0] if msg else type(err).__name__
    # OmegaConf's validation errors put the key on a later line ("full_key: ...").
    for line in msg[1:]:
        if line.strip().startswith("full_key:"):
            text = f"{line.strip()[len('full_key:'):].strip()}: {text}"
            break
    return text


def _missing_option(err: BaseException) -> str | None:
    """``policy=foo`` (an option no group file provides): "policy: expected one of [...], got 'foo'"."""
    import re

    m = re.search(r"Could not find '([\w/]+)/([^'/]+)'", str(err))
    group = conf_dir() / m.group(1) if m else None
    if group is None or not group.is_dir():
        return None
    options = sorted(p.stem for p in group.glob("*.yaml"))
    return f"{m.group(1).replace('/', '.')}: expected one of {options}, got {m.group(2)!r}"


def prevalidate(command: str, overrides: list[str]) -> None:
    """Compose the config for every point of the sweep and validate it (exit 2 on the first error)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from egg_agent.config import register, validate
    from egg_agent.errors import EggError

    register()
    plain = [o for o in overrides if not o.lstrip("+~").startswith("hydra")]
    try:
        parsed = OverridesParser.create().parse_overrides(plain)
    except Exception as err:  # noqa: BLE001 - any parse error is the user's override
        fail(f"bad override: {_first_line(err)}")
    choices = []
    for o in parsed:
        if o.is_sweep_override():
            prefix = o.input_line.split("=", 1)[0]
            choices.append([f"{prefix}={v}" for v in o.sweep_string_iterator()])
        else:
            choices.append([o.input_line])
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        for combo in itertools.islice(itertools.product(*choices), 64):
            try:
                cfg = compose(config_name="config", overrides=[f"command={command}", *combo])
                validate(cfg)
            except EggError as err:
                fail(str(err))
            except Exception as err:  # noqa: BLE001 - composition errors: wrong type, unknown key, ...
                fail(_missing_option(err) or _first_line(err))
    GlobalHydra.instance().clear()


#: ``COMMAND KEY=...`` shorthands for the node a command reads (``evaluate checkpoint=X``).
SHORTHANDS = {"evaluate": {"checkpoint": "eval.checkpoint"}, "report": {"path": "report.path"}}
#: a bare first argument of these commands is a path (``report PATH``)
POSITIONAL = {"report": "report.path", "evaluate": "eval.checkpoint"}


#: Hydra flags that take a value (``--cfg job``)
VALUE_FLAGS = {"--cfg", "-c", "--package", "-p", "--config-path", "-cp", "--config-name", "-cn", "--config-dir",
               "-cd", "--experimental-rerun"}


def split_flags(args: list[str]) -> tuple[list[str], list[str]]:
    """Hydra's flags (with their values) apart from the overrides; flags go first on Hydra's command line."""
    flags, overrides, i = [], [], 0
    while i < len(args):
        a = args[i]
        if a.startswith("-"):
            flags.append(a)
            if a in VALUE_FLAGS and i + 1 < len(args):
                flags.append(args[i + 1])
                i += 1
        else:
            overrides.append(a)
        i += 1
    return flags, overrides


def quote(value: str) -> str:
    """Quote a path for Hydra's override grammar (multirun job dirs hold '=' and ',')."""
    if value[:1] in ("'", '"'):
        return value
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def shorthand(command: str, rest: list[str]) -> list[str]:
    out = []
    for i, a in enumerate(rest):
        if i == 0 and command in POSITIONAL and not a.startswith(("-", "+", "~")) and "=" not in a:
            a = f"{POSITIONAL[command]}={quote(str(Path(a).expanduser().resolve()))}"
        key = a.split("=", 1)[0]
        if "=" in a and key in SHORTHANDS.get(command, {}):
            a = f"{SHORTHANDS[command][key]}={quote(a.split('=', 1)[1])}"
        out.append(a)
    return out


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmds = available_commands()
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage(cmds))
        return
    command, rest = argv[0], argv[1:]
    if command not in cmds:
        fail(f"unknown command {command!r}; expected one of {', '.join(cmds)}")
    rest = shorthand(command, rest)
    flags, overrides = split_flags(rest)
    if command in DEFAULT_EXPERIMENT and not any(o.startswith("+experiment=") for o in overrides):
        overrides.insert(0, f"+experiment={DEFAULT_EXPERIMENT[command]}")
    multirun = any(a in ("-m", "--multirun") for a in flags)
    info_only = any(a not in ("-m", "--multirun") for a in flags if a.startswith("-"))
    if not info_only:
        prevalidate(command, overrides)
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S_%f")
    extra = [f"command={command}"]
    if not any(a.startswith("hydra.run.dir=") for a in rest):
        extra.append(f"hydra.run.dir=outputs/{command}/{stamp}")
    sweep_dir = None
    if multirun and not any(a.startswith("hydra.sweep.dir=") for a in rest):
        sweep_dir = f"outputs/multirun/{command}/{stamp}"
        extra.append(f"hydra.sweep.dir={sweep_dir}")
    for a in rest:
        if a.startswith("hydra.sweep.dir="):
            sweep_dir = a.split("=", 1)[1]
    from egg_agent.config import register

    register()  # the schema and the ${egg.shared:...} resolver, before Hydra composes
    sys.argv = [f"egg_agent {command}", *flags, *extra, *overrides]
    hydra_entry()
    if multirun and not info_only and sweep_dir is not None:
        print(f"run dir: {Path(sweep_dir).resolve()}")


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
    """The Hydra task function of every command: validate, dispatch, ``summary.json``, ``run dir:`` line."""
    from egg_agent.atomic import write_json
    from egg_agent.config import register, validate
    from egg_agent.errors import EggError

    register()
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
