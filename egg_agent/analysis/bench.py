"""Model benchmarks: policy step latency, MTRNN training epoch time (ours vs
the plain per-step implementation, same run, same data), and the peak memory of a process that loads a
checkpoint and runs policy steps. Every function returns a plain dict; small sizes keep tests fast.

    python -m egg_agent.analysis.bench            # full sizes, prints JSON
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import torch

from egg_agent.data.normalize import DEFAULT_RANGES, SENSOR_KEYS, Normalizer
from egg_agent.policy.config import CAEConfig, ModelConfig, MTRNNConfig
from egg_agent.policy.io import io_layout
from egg_agent.policy.loss import mtrnn_loss
from egg_agent.policy.mtrnn import MTRNNCell


@contextmanager
def num_threads(n: int | None):
    """Temporarily set torch's intra-op thread count (None: leave it)."""
    old = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "python": platform.python_version(), "cpu_flags": cpu_vector_flags()}


#: The vector extensions that explain a kernel's speed (x86 and Arm names as /proc/cpuinfo spells them).
VECTOR_FLAGS = ("sse", "sse2", "ssse3", "sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq",
                "avx512cd", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "amx_tile", "neon", "asimd", "sve",
                "sve2")


def cpu_vector_flags() -> list[str]:
    """The vector extensions this CPU reports (``machine.cpu_flags``), in :data:`VECTOR_FLAGS` order."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                have = set(line.split(":", 1)[1].split())
                return [f for f in VECTOR_FLAGS if f in have]
    except OSError:
        pass
    return []


def _quantiles(ts_s: list[float]) -> dict:
    ms = sorted(t * 1e3 for t in ts_s)
    return {"median": statistics.median(ms), "p90": ms[min(len(ms) - 1, int(0.9 * len(ms)))], "min": ms[0],
            "mean": statistics.fmean(ms)}


def dummy_normalizer() -> Normalizer:
    """Unit statistics (the benchmarks do not depend on their values)."""
    widths = {"motor": 7, "torque": 7, "tactile": 4}
    return Normalizer({m: (-torch.ones(w), torch.ones(w)) for m, w in widths.items()}, DEFAULT_RANGES)


def dummy_step_td(cfg: ModelConfig, seed: int = 0):
    """One observation in the data schema (random images at the configured size)."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    s = int(cfg.cae.image_size)
    obs = {"joint_angle": torch.rand(7, generator=g) - 0.5, "joint_torque": torch.randn(7, generator=g),
           "tactile": torch.rand(4, generator=g)}
    views = [m.split("_", 1)[1] for m in cfg.modalities if m.startswith("image_")]
    if views:
        obs["image"] = {v: torch.randint(0, 256, (3, s, s), generator=g, dtype=torch.uint8) for v in views}
    assert set(SENSOR_KEYS) == {"motor", "torque", "tactile"}
    return TensorDict({"observation": obs, "is_init": torch.ones(1, dtype=torch.bool)}, [])


def run_policy_steps(policy, td, steps: int, times: list | None = None, state=None, start: int = 0,
                     cpu_times: list | None = None):
    """Run ``steps`` policy steps on batch-1 observations carrying the recurrent state; per-step seconds.

    ``times`` / ``cpu_times`` (lists to append to), ``state`` and ``start`` (the step index; step 0 is
    an episode start) let a caller interleave several policies in blocks; then the return value is the
    recurrent state to pass to the next block."""
    own = times is None
    times = [] if own else times
    for i in range(start, start + steps):
        step_td = td.clone(recurse=False)
        step_td["is_init"] = torch.tensor([i == 0])
        if state is not None:
            step_td["mtrnn", "state"] = state
        t0, c0 = time.perf_counter(), time.thread_time()
        out = policy(step_td)
        times.append(time.perf_counter() - t0)
        if cpu_times is not None:
            cpu_times.append(time.thread_time() - c0)
        state = out["next", "mtrnn", "state"]
    return times if own else state


def policy_step_ms(cfg: ModelConfig | None = None, steps: int = 200, warmup: int = 20, threads: int | None = 1,
                   compare=("fp32",), block: int = 50) -> dict:
    """Latency of one policy step (both CAE encoders + attention + MTRNN, batch 1, CPU, inference mode)
    of the DEPLOYED policy (``make_policy(..., inference=True)``: weights as ``cfg.inference_weights``,
    "int8" by default), and for comparison of the same policy with the ``compare`` weight formats.

    Top-level ``median`` / ``p90`` / ``min`` / ``mean`` (ms) and ``weights_read_mb`` are the deployed
    mode (``inference_weights``); ``compare`` modes are sub-dicts with the same keys (e.g. ``fp32``).
    ``cpu_median`` (thread CPU ms per step) is less sensitive to other load on the machine than the
    wall clock. The modes run interleaved in blocks of ``block`` steps, so they see the same load.

    ``threads``: torch intra-op threads for the measurement (default 1: at batch 1 a second thread
    only adds synchronisation on a small, shared machine; None keeps the current setting).
    ``weights_read_mb``: bytes of the tensors the deployed step holds (every one is read once per step:
    the floor at batch 1 is streaming them).
    """
    from egg_agent.policy.fast.quant import weights_bytes
    from egg_agent.policy.model import build_model, make_policy

    cfg = ModelConfig() if cfg is None else cfg
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    norm = dummy_normalizer()
    modes = [cfg.inference_weights, *[m for m in compare if m != cfg.inference_weights]]
    policies = {m: make_policy(cfg, norm, model, image_input="image", inference=True, inference_weights=m) for m in modes}
    td = dummy_step_td(cfg)
    times = {m: [] for m in modes}
    cpu = {m: [] for m in modes}
    with num_threads(threads), torch.inference_mode():
        for m in modes:
            run_policy_steps(policies[m], td, warmup)
        states = dict.fromkeys(modes)
        done = 0
        while done < steps:
            n = min(block, steps - done)
            for m in modes:
                states[m] = run_policy_steps(policies[m], td, n, times[m], states[m], done, cpu[m])
            done += n
        res = {}
        for m in modes:
            r = _quantiles(times[m])
            r["cpu_median"] = statistics.median(cpu[m]) * 1e3
            r["weights_read_mb"] = weights_bytes(policies[m]) / 1e6
            res[m] = r
        out = dict(res[modes[0]])
        out.update(inference_weights=modes[0], steps=steps, threads=torch.get_num_threads(),
                   image_size=int(cfg.cae.image_size))
        out.update({m: res[m] for m in modes[1:]})
    return out


def _epoch(cell, t_seq, impl) -> tuple[float, float, float, dict]:
    cell.zero_grad(set_to_none=True)
    c0, t0 = time.process_time(), time.perf_counter()
    loss, _ = mtrnn_loss(cell, t_seq, None, impl)
    loss.backward()
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    return dt, dc, float(loss.detach()), {n: p.grad.detach().clone() for n, p in cell.named_parameters()}


def mtrnn_epoch_s(episodes: int = 32, steps: int = 500, cfg: ModelConfig | None = None, repeats: int = 3,
                  plain_threads: int | None = None, ours_threads: int | None = 1, plain_1thread: bool = True,
                  builds: list[str] | tuple = ()) -> dict:
    """One MTRNN training epoch (forward + BPTT over ``episodes`` x ``steps``, the paper's sizes by
    default: 68-dim IO, Cf 30, Cs 7), ours ("fast": :mod:`egg_agent.policy.fast.bptt`) vs the plain
    per-step nn.Linear implementation, on the same weights and data in the same process.

    Each runs at its best setting as a user's training would: ``ours`` at ``ours_threads`` torch threads
    (default 1, the trainer's ``train.threads``) with the C kernel's lane blocks split between its own
    threads (``kernel_threads``: :func:`egg_agent.policy.fast.ckernel.default_threads`, the process's
    cores), and again with everything on one thread (``ours_1thread``); ``plain`` at ``plain_threads``
    (None: the current setting) and, with ``plain_1thread``, at one thread (it is faster than two here). Wall-clock seconds are the best of
    ``repeats`` (``*_cpu``: process CPU seconds of that kind, less sensitive to other load on the machine).
    ``speedup`` is the faster ours over the faster plain. ``build``: the compiler, flags and lane count of
    the kernel. ``builds``: extra kernels measured at one thread, each a string of compiler flags appended
    to the default ones (e.g. ``"-march=x86-64-v3"``: the AVX2 kernel on an AVX-512 machine), reported in
    ``by_build`` with their speed-up over the same plain figure.
    """
    from egg_agent.policy.fast import bptt as mtrnn_fast
    from egg_agent.policy.fast import ckernel

    cfg = ModelConfig() if cfg is None else cfg
    torch.manual_seed(0)
    layout = io_layout(cfg)
    cell = MTRNNCell.from_config(layout, cfg)
    t_seq = torch.rand(episodes, steps, layout[-1][2]) * 1.8 - 0.9
    res: dict = {"episodes": episodes, "steps": steps, "io_dim": layout[-1][2]}

    def measure(impl, threads, n):
        with num_threads(threads):
            runs = [_epoch(cell, t_seq, impl) for _ in range(n)]
            return min(r[0] for r in runs), min(r[1] for r in runs), runs[0][2], runs[0][3], torch.get_num_threads()

    _epoch(cell, t_seq[:, :8], "fast")  # warm-up (builds the C kernel on first use)
    res["ours"], res["ours_cpu"], loss_f, grads_f, res["ours_threads"] = measure("fast", ours_threads, repeats)
    res["kernel_threads"] = ckernel.default_threads()
    with ckernel.threads(1):
        res["ours_1thread"], res["ours_1thread_cpu"], _, _, _ = measure("fast", 1, repeats)
    n_plain = max(1, repeats - 1)
    res["plain"], res["plain_cpu"], loss_p, grads_p, res["plain_threads"] = measure("plain", plain_threads, n_plain)
    if plain_1thread:
        res["plain_1thread"], res["plain_1thread_cpu"], _, _, _ = measure("plain", 1, n_plain)
    best_plain = min(res["plain"], res.get("plain_1thread", res["plain"]))
    res["speedup"] = best_plain / min(res["ours"], res["ours_1thread"])
    res["loss_diff"] = abs(loss_f - loss_p)
    res["grad_max_abs_diff"] = max(float((grads_f[n] - grads_p[n]).abs().max()) for n in grads_p)
    res["kernel"] = mtrnn_fast.backend_name()
    res["build"] = ckernel.build_info()
    if builds and res["kernel"] == "c":
        res["by_build"] = {}
        for flags in builds:
            with ckernel.using(ckernel.build(flags.split())) as lib:
                _epoch(cell, t_seq[:, :8], "fast")
                dt, dc, loss_b, _, _ = measure("fast", ours_threads, repeats)
                with ckernel.threads(1):
                    dt1, dc1, _, _, _ = measure("fast", 1, repeats)
                res["by_build"][flags] = {"ours": dt, "ours_cpu": dc, "ours_1thread": dt1, "ours_1thread_cpu": dc1,
                                          "speedup": best_plain / min(dt, dt1), "loss_diff": abs(loss_b - loss_p),
                                          "build": dict(lib.build)}
    return res


def cae_frames_per_s(image_size: int = 128, batch: int = 32, steps: int = 4, rounds: int = 3,
                     threads: int | None = None, cfg: CAEConfig | None = None) -> dict:
    """CAE training throughput (Eq. 1): frames per second of the trainer's own step
    (:func:`egg_agent.training.trainer.cae_train_step` with :func:`~egg_agent.training.trainer.cae_optimizer`)
    on random ``image_size`` frames, the best of ``rounds`` rounds of ``steps`` batches; and the same with
    the per-parameter Adam loop the trainer used before (``frames_per_s_loop_adam``), in the same run, so
    the ratio can be read on any machine. ``threads``: torch intra-op threads (None: the current setting)."""
    from egg_agent.policy.cae import CAE
    from egg_agent.training.trainer import cae_optimizer, cae_train_step

    cfg = CAEConfig(image_size=image_size) if cfg is None else cfg
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (batch * steps, 3, image_size, image_size), dtype=torch.uint8, generator=gen)
    out: dict = {"image_size": image_size, "batch": batch, "steps": steps}

    def make(make_opt):
        torch.manual_seed(0)
        cae = CAE(cfg, 20).train()
        opt = make_opt(cae.parameters())
        cae_train_step(cae, opt, frames[:batch])  # warm-up
        return cae, opt

    def one_round(cae, opt) -> float:
        t0 = time.perf_counter()
        for i in range(steps):
            cae_train_step(cae, opt, frames[i * batch:(i + 1) * batch])
        return batch * steps / (time.perf_counter() - t0)

    with num_threads(threads):
        out["threads"] = torch.get_num_threads()
        ours, loop = make(lambda p: cae_optimizer(p, 1e-3)), make(lambda p: torch.optim.Adam(p, lr=1e-3, foreach=False))
        rates: dict = {"frames_per_s": [], "frames_per_s_loop_adam": []}
        for _ in range(rounds):  # alternating, so a change in the machine's load hits both alike
            rates["frames_per_s"].append(one_round(*ours))
            rates["frames_per_s_loop_adam"].append(one_round(*loop))
        out.update({k: max(v) for k, v in rates.items()})
    out["optimizer"] = "adam fused" if ours[1].defaults.get("fused") else "adam"
    out["speedup"] = out["frames_per_s"] / out["frames_per_s_loop_adam"]
    return out


def write_dummy_checkpoint(path, cfg: ModelConfig | None = None, seed: int = 0) -> Path:
    """A checkpoint in the project's format with random weights (``torch.load(weights_only=True)``-safe)."""
    from egg_agent.atomic import torch_save
    from egg_agent.policy.model import build_model

    cfg = ModelConfig() if cfg is None else cfg
    torch.manual_seed(seed)
    model = build_model(cfg)
    ckpt = {"format": 1, "model": model.state_dict(), "normalizer": dummy_normalizer().state_dict(),
            "config": json.dumps({"model": asdict(cfg)})}
    torch_save(ckpt, path)
    return Path(path)


def _peak_rss_kb() -> float:
    """This process's peak resident set (KiB): ``VmHWM`` of its own address space. ``ru_maxrss`` is not used
    where ``/proc`` exists: Linux carries it across fork + exec, so a child started by a big parent would
    report the parent's peak."""
    import resource

    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    except OSError:
        pass
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _rss_child(ckpt_path: str, steps: int, threads: int | None, inference_weights: str | None = None) -> dict:

    if threads:
        torch.set_num_threads(threads)
    from egg_agent.policy.model import load_policy_checkpoint

    policy, _, cfg, _ = load_policy_checkpoint(ckpt_path, image_input="image", inference_weights=inference_weights)
    td = dummy_step_td(cfg)
    with torch.inference_mode():
        ts = run_policy_steps(policy, td, steps)
    peak_kb = _peak_rss_kb()
    return {"peak_rss_mb": peak_kb / 1024.0, "steps": steps, "step_ms_median": statistics.median(ts) * 1e3,
            "inference_weights": inference_weights or cfg.inference_weights, "torchrl_imported": "torchrl" in sys.modules}


def policy_peak_rss_mb(checkpoint: str | os.PathLike | None = None, steps: int = 1000, cfg: ModelConfig | None = None,
                       threads: int | None = 1, timeout: float = 600.0, inference_weights: str | None = None) -> dict:
    """Peak resident memory (MiB) of a fresh process that loads ``checkpoint`` (a dummy one with the
    paper's sizes when None) as the deployed policy (``load_policy_checkpoint``; weights as the
    checkpoint's ``model.inference_weights`` unless ``inference_weights`` is given) and runs ``steps``
    policy steps at batch 1."""
    with tempfile.TemporaryDirectory(prefix="egg_bench_") as tmp:
        if checkpoint is None:
            checkpoint = write_dummy_checkpoint(Path(tmp) / "ckpt.pt", cfg)
        cmd = [sys.executable, "-m", "egg_agent.analysis.bench", "--rss-child", str(checkpoint), str(steps), str(threads or 0),
               inference_weights or ""]
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"policy_peak_rss_mb child failed: {proc.stderr.strip().splitlines()[-1:]}")
        return json.loads(proc.stdout.strip().splitlines()[-1])


def run_all(quick: bool = False) -> dict:
    """All model benchmarks at full size (``quick``: tiny sizes, for smoke tests)."""
    if quick:
        small = ModelConfig(cae=CAEConfig(image_size=32, fc_hidden=64), mtrnn=MTRNNConfig(cf_size=8, cs_size=3))
        return {"policy_step_ms": policy_step_ms(small, steps=10, warmup=2),
                "mtrnn_epoch_s": mtrnn_epoch_s(episodes=4, steps=20, cfg=small, repeats=1),
                **cae_bench_keys(cae_frames_per_s(image_size=32, batch=4, steps=1, rounds=1)),
                "policy_peak_rss_mb": policy_peak_rss_mb(steps=10, cfg=small), "machine": machine_info()}
    return {"policy_step_ms": policy_step_ms(), "mtrnn_epoch_s": mtrnn_epoch_s(), **cae_bench_keys(cae_frames_per_s()),
            "policy_peak_rss_mb": policy_peak_rss_mb(), "machine": machine_info()}


def cae_bench_keys(cae: dict) -> dict:
    """bench.json's CAE entries: ``cae_frames_per_s`` (the number) and ``cae_train`` (how it was measured)."""
    return {"cae_frames_per_s": cae["frames_per_s"], "cae_train": cae}


def _rss_child_main(argv) -> None:
    """The child process of :func:`policy_peak_rss_mb` (``python -m egg_agent.analysis.bench --rss-child``)."""
    print(json.dumps(_rss_child(argv[1], int(argv[2]), int(argv[3]) or None, (argv[4] if len(argv) > 4 else "") or None)))


if __name__ == "__main__" and sys.argv[1:2] == ["--rss-child"]:
    _rss_child_main(sys.argv[1:])
