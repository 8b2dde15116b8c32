"""``python -m egg_agent bench``: the performance benchmarks of docs/design.md, in one run.

Writes ``bench.json`` (``policy_step_ms: {median, p90}``, ``mtrnn_epoch_s: {ours, plain}`` measured in
the same run on the same data, ``policy_peak_rss_mb``, ``sim_episode_s``, ``machine``) and ``bench.md``
(a markdown table) to the run dir. Sizes come from the ``bench`` config node; the model sizes are the
configured model's (the paper's by default).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from egg_agent.analysis import bench as bench_model
from egg_agent.atomic import write_json, write_text
from egg_agent.config import to_container
from egg_agent.logs import note
from egg_agent.policy.config import model_config_from_dict


def markdown(b: dict) -> str:
    m = b["machine"]
    p = b["policy_step_ms"]
    mode = p.get("inference_weights", "fp32")
    rows = [
        (f"policy step, batch 1 (2 CAE encoders + attention + MTRNN), {mode} weights, median",
         f"{p['median']:.2f} ms", "≤ 5 ms"),
        (f"policy step, {mode}, p90 (weights read per step)", f"{p['p90']:.2f} ms ({p.get('weights_read_mb', 0):.1f} MB)", ""),
    ]
    if "fp32" in p:
        rows.append(("policy step, fp32 weights, median / p90 (weights read)",
                     f"{p['fp32']['median']:.2f} / {p['fp32']['p90']:.2f} ms ({p['fp32'].get('weights_read_mb', 0):.1f} MB)", ""))
    e = b["mtrnn_epoch_s"]
    rows += [
        (f"MTRNN epoch ({e['episodes']} ep × {e['steps']} steps, {e['io_dim']}-dim IO), ours ({e.get('kernel', '')}: "
         f"kernel on {e.get('kernel_threads', 1)} threads, torch {e['ours_threads']})", f"{e['ours']:.3f} s",
         "≥ 10× faster than plain"),
        (f"MTRNN epoch, plain per-step nn.Linear ({e['plain_threads']} threads)", f"{e['plain']:.3f} s", ""),
    ]
    if "plain_1thread" in e:
        rows.append(("MTRNN epoch, plain per-step nn.Linear (1 thread)", f"{e['plain_1thread']:.3f} s", ""))
    rows.append(("MTRNN epoch, ours at 1 thread", f"{e['ours_1thread']:.3f} s", ""))
    rows.append(("speed-up, the faster ours vs the faster plain (loss diff)", f"{e['speedup']:.1f}× ({e['loss_diff']:.1e})",
                 "≥ 10×"))
    if e.get("build"):
        bd = e["build"]
        rows.append(("MTRNN kernel build", f"{bd['compiler']}; {bd['lanes']} lanes; `{' '.join(bd['flags'])}`", ""))
    for flags, r in (e.get("by_build") or {}).items():
        rows.append((f"MTRNN epoch, ours built with `{flags}` ({r['build']['lanes']} lanes): kernel on "
                     f"{e.get('kernel_threads', '?')} threads / all on 1 thread",
                     f"{r['ours']:.3f} s / {r['ours_1thread']:.3f} s ({r['speedup']:.1f}× plain)", ""))
    if "cae_train" in b:
        ct = b["cae_train"]
        rows.append((f"CAE training, {ct['image_size']} px, batch {ct['batch']}, {ct['optimizer']} "
                     f"({ct['threads']} threads)", f"{ct['frames_per_s']:.0f} frames/s", ""))
        rows.append(("CAE training, per-parameter Adam loop (the trainer's before), same run",
                     f"{ct['frames_per_s_loop_adam']:.0f} frames/s (ours {ct['speedup']:.2f}×)", "ours ≥ 1.5×"))
    r = b["policy_peak_rss_mb"]
    rows.append((f"peak RSS: load checkpoint + {r['steps']} policy steps", f"{r['peak_rss_mb']:.0f} MB", "≤ 600 MB"))
    if b.get("sim_episode_s") is not None:
        s = b.get("sim", {})
        rows.append((f"sim: one default episode ({s.get('steps', '?')} steps, both images every step)",
                     f"{b['sim_episode_s']:.1f} s", "≤ 30 s"))
        if "step_ms" in s:
            rows.append(("sim: step median / max", f"{s['step_ms']['median']:.1f} / {s['step_ms']['max']:.1f} ms",
                         "max ≤ 5× median"))
    flags = ", ".join(m.get("cpu_flags") or []) or "unknown"
    lines = [f"Machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} ({m['torch_threads']} threads); "
             f"vector extensions: {flags}", "",
             "| benchmark | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {v} | {t} |" for a, v, t in rows]
    return "\n".join(lines) + "\n"


def run(cfg: DictConfig, run_dir: Path) -> dict:
    c = cfg.bench
    model_cfg = model_config_from_dict(cfg.model)
    note("bench: policy step latency ...")
    machine = bench_model.machine_info()  # before the benchmarks change torch's thread setting
    out = {"policy_step_ms": bench_model.policy_step_ms(model_cfg, steps=int(c.policy_steps))}
    note("bench: MTRNN training epoch, ours vs plain ...")
    out["mtrnn_epoch_s"] = bench_model.mtrnn_epoch_s(episodes=int(c.mtrnn_episodes), steps=int(c.mtrnn_steps),
                                                     cfg=model_cfg, repeats=int(c.mtrnn_epochs),
                                                     builds=list(c.mtrnn_builds))
    if out["mtrnn_epoch_s"].get("by_build") is None and c.mtrnn_builds:
        note("note: bench.mtrnn_builds skipped: no C kernel (" + str(out["mtrnn_epoch_s"].get("kernel")) + ")")
    note(f"bench: CAE training throughput at {c.cae_image_size} px ...")
    out.update(bench_model.cae_bench_keys(bench_model.cae_frames_per_s(
        image_size=int(c.cae_image_size), batch=int(c.cae_batch), steps=int(c.cae_steps))))
    note("bench: peak memory of a policy process ...")
    out["policy_peak_rss_mb"] = bench_model.policy_peak_rss_mb(steps=int(c.rss_steps), cfg=model_cfg)
    out["sim_episode_s"] = None
    if c.sim:
        from envs.bench import sim_episode_benchmark

        note("bench: one default sim episode ...")
        sim = sim_episode_benchmark(n_steps=c.sim_steps or None)
        out["sim"] = sim
        out["sim_episode_s"] = sim["sim_episode_s"]
    if c.by_policy.enabled:  # the policy group's algorithms side by side (egg_agent/analysis/bench_policies.py)
        from egg_agent.analysis.bench_policies import bench_by_policy, by_policy_markdown

        note("bench: policies (mtrnn, act, bc_rnn): training memory and epoch, step latency ...")
        bp = c.by_policy
        out["by_policy"] = bench_by_policy(to_container(cfg.model), to_container(cfg.policy), list(bp.policies),
                                           int(bp.episodes), int(bp.steps), int(bp.epochs), int(bp.policy_steps),
                                           batch_episodes=int(cfg.data.batch_episodes))
    out["machine"] = machine
    write_json(run_dir / "bench.json", out)
    md = markdown(out) + ("\n" + by_policy_markdown(out["by_policy"]) if out.get("by_policy") else "")
    write_text(run_dir / "bench.md", md)
    print(md)
    return {"bench": str(run_dir / "bench.json"), "table_md": str(run_dir / "bench.md"),
            "policy_step_ms": out["policy_step_ms"]["median"], "mtrnn_speedup": out["mtrnn_epoch_s"]["speedup"],
            "policy_peak_rss_mb": out["policy_peak_rss_mb"]["peak_rss_mb"], "sim_episode_s": out["sim_episode_s"],
            "cae_frames_per_s": out["cae_frames_per_s"]}
