"""``bench.json`` -> ``by_policy``: the ``policy`` group's algorithms (mtrnn, act, bc_rnn) measured the same
way (docs/design.md, "bench"), each in a fresh child process so its memory is its own:

* ``train_peak_rss_mb``: the child's own ``VmHWM`` (``/proc/self/status``) after it built the whole
  model (both CAEs at the configured sizes + the policy network), as the trainer holds it, and trained the
  policy stage ``epochs`` epochs on the data below -- the peak of a training process's policy stage;
* ``epoch_s``: wall seconds per training epoch on that data (``median``, ``min``; the trainer's own
  epoch code: ``fit_mtrnn``'s batches and Eq. 11 for the MTRNN, :func:`egg_agent.training.trainer.policy_epoch`
  for the others), one torch thread;
* ``policy_step_ms``: the deployed policy's step at batch 1 (normalise -> both CAE encoders -> the
  policy network -> action, the recurrent state carried), ``median`` / ``p90``; ``net_step_ms``: the policy
  network alone on T[t];
* ``params`` (the policy network's), ``params_total`` (with the CAEs).

The data are the same for every policy: ``episodes`` x ``steps`` smooth synthetic IO vectors T[t] in the
normalised range (sinusoids of random frequency and phase per dimension; the targets are T itself), so
the numbers compare the algorithms, not the data.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

POLICIES = ("mtrnn", "act", "bc_rnn")


def synthetic_io(episodes: int, steps: int, dim: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """T [episodes, steps, dim] of smooth sinusoids in [-0.9, 0.9] and an all-valid mask."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(steps, dtype=torch.float32)[None, :, None]
    freq = 0.02 + 0.1 * torch.rand(episodes, 1, dim, generator=g)
    phase = 6.283 * torch.rand(episodes, 1, dim, generator=g)
    return 0.9 * torch.sin(freq * t + phase), torch.ones(episodes, steps, dtype=torch.bool)


def _quantiles_ms(ts: list[float]) -> dict:
    ms = sorted(x * 1e3 for x in ts)
    return {"median": statistics.median(ms), "p90": ms[min(len(ms) - 1, int(0.9 * len(ms)))]}


def _carry_state(out, keys) -> dict:
    return {k: out.get(("next", *k)) for k in keys if ("next", *k) in out.keys(True)}


def _child(args: dict) -> dict:
    """One policy's measurements (module docstring), in this process."""
    from egg_agent.analysis.bench import _peak_rss_kb, dummy_normalizer, dummy_step_td
    from egg_agent.policy.config import model_config_from_dict, policy_config_from_dict
    from egg_agent.policy.io import IO_KEY, io_layout
    from egg_agent.policy.loss import mtrnn_loss
    from egg_agent.policy.model import build_model, make_policy
    from egg_agent.policy.registry import state_keys
    from egg_agent.training.trainer import policy_epoch

    torch.set_num_threads(int(args["threads"]))
    torch.manual_seed(0)
    model_cfg = model_config_from_dict(args["model"])
    policy_cfg = policy_config_from_dict({**args["policy"], "name": args["name"]})
    name = policy_cfg.name
    model = build_model(model_cfg, None if name == "mtrnn" else policy_cfg)
    net = model.net
    D = io_layout(model_cfg)[-1][2]
    T, mask = synthetic_io(int(args["episodes"]), int(args["steps"]), D)
    gen = torch.Generator().manual_seed(0)
    times = []
    if name == "mtrnn":
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        batch = min(int(args["batch_episodes"]), T.shape[0])
        for _ in range(int(args["epochs"])):
            t0 = time.perf_counter()
            perm = torch.randperm(T.shape[0], generator=gen)
            for i in range(0, T.shape[0], batch):
                idx = perm[i:i + batch]
                loss, _ = mtrnn_loss(net, T[idx], mask[idx], impl="fast", inputs=T[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            times.append(time.perf_counter() - t0)
    else:
        pc = getattr(policy_cfg, name)
        data = net.training_data(T, T, mask)
        opt = torch.optim.AdamW(net.parameters(), lr=float(pc.lr), weight_decay=float(pc.weight_decay))
        loss_fn = net.make_loss()
        for _ in range(int(args["epochs"])):
            t0 = time.perf_counter()
            net.train()
            policy_epoch(net, loss_fn, data, opt, int(pc.batch_size), gen)
            times.append(time.perf_counter() - t0)
    peak_mb = _peak_rss_kb() / 1024.0
    net.eval()
    keys = list(state_keys().values())
    policy = make_policy(model_cfg, dummy_normalizer(), model, image_input="image", inference=True)
    td = dummy_step_td(model_cfg)
    step_s, net_s = [], []
    actor = net if name == "mtrnn" else net.actor()
    with torch.inference_mode():
        state, nstate = {}, {}
        for i in range(int(args["warmup"]) + int(args["policy_steps"])):
            s = td.clone(recurse=False)
            s["is_init"] = torch.tensor([i == 0])
            out, dt, state = _timed_step(policy, s, state, keys)
            nout, dn, nstate = _timed_step(actor, out.select(IO_KEY, "is_init").clone(), nstate, keys)
            if i >= int(args["warmup"]):
                step_s.append(dt)
                net_s.append(dn)
    return {"params": sum(p.numel() for p in net.parameters()),
            "params_total": sum(p.numel() for p in model.parameters()),
            "train_peak_rss_mb": round(peak_mb, 1),
            "epoch_s": {"median": statistics.median(times), "min": min(times), "epochs": len(times)},
            "policy_step_ms": _quantiles_ms(step_s), "net_step_ms": _quantiles_ms(net_s),
            "data": {"episodes": int(args["episodes"]), "steps": int(args["steps"]), "io_dim": D},
            "threads": torch.get_num_threads()}


def _timed_step(module, td, state: dict, keys):
    """One step of ``module`` on ``td`` with the recurrent ``state`` carried in: ``(out, seconds, next state)``."""
    for k, v in state.items():
        td[k] = v
    t0 = time.perf_counter()
    out = module(td)
    dt = time.perf_counter() - t0
    return out, dt, _carry_state(out, keys)


def bench_by_policy(model: dict, policy: dict, policies=POLICIES, episodes: int = 32, steps: int = 300,
                    epochs: int = 2, policy_steps: int = 200, warmup: int = 10, batch_episodes: int = 8,
                    threads: int = 1, timeout: float = 1200.0) -> dict:
    """``{name: {...}}`` for each of ``policies`` (module docstring), each measured in its own child process.
    ``model`` / ``policy``: the ``model`` and ``policy`` config nodes as plain dicts (their sizes are used;
    ``policy.name`` is replaced by each name in turn)."""
    out = {}
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    for name in policies:
        args = {"name": name, "model": model, "policy": policy, "episodes": episodes, "steps": steps,
                "epochs": epochs, "policy_steps": policy_steps, "warmup": warmup, "batch_episodes": batch_episodes,
                "threads": threads}
        proc = subprocess.run([sys.executable, "-m", "egg_agent.analysis.bench_policies", "--child", json.dumps(args)],
                              capture_output=True, text=True, timeout=timeout, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"bench by_policy ({name}) child failed: {proc.stderr.strip().splitlines()[-1:]}")
        out[name] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def by_policy_markdown(by: dict) -> str:
    """The ``by_policy`` table (one row per policy) for ``bench.md``."""
    if not by:
        return ""
    d = next(iter(by.values()))["data"]
    lines = [f"Policies (training: {d['episodes']} episodes x {d['steps']} steps of {d['io_dim']}-dim T[t], "
             "synthetic; one torch thread)", "",
             "| policy | params (policy / with CAEs) | training peak RSS | epoch | step, batch 1: median / p90 | "
             "network alone: median / p90 |", "|---|---|---|---|---|---|"]
    for name, r in by.items():
        lines.append(f"| {name} | {r['params'] / 1e6:.3f} M / {r['params_total'] / 1e6:.1f} M | "
                     f"{r['train_peak_rss_mb']:.0f} MB | {r['epoch_s']['median']:.2f} s | "
                     f"{r['policy_step_ms']['median']:.2f} / {r['policy_step_ms']['p90']:.2f} ms | "
                     f"{r['net_step_ms']['median']:.2f} / {r['net_step_ms']['p90']:.2f} ms |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__" and sys.argv[1:2] == ["--child"]:
    print(json.dumps(_child(json.loads(sys.argv[2]))))
