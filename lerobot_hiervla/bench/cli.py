"""`hiervla-bench`: HierVLA vs LeRobot's SmolVLA and Diffusion Policy, on this machine, in one run.

    hiervla-bench --quick --json outputs/bench.json            # a few minutes on a 2-core CPU
    hiervla-bench --json out.json --plot docs/latency_vs_horizon.png --doc docs/benchmarks.md

Every model is random-initialised at its published size (no downloads: the SmolVLM2-500M architecture
comes from a config-only folder). Batch 1, two 256² cameras (LIBERO), 8-d state, 7-d actions, torch
threads pinned (`--threads`, default 2). The JSON holds every number plus a top-level `ratios` object;
`--tiny` shrinks every model (harness smoke test only: its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

RATIO_TARGETS = {"step_latency_vs_smolvla": ("<=", 0.125), "step_latency_vs_floor": ("<=", 1.15),
                 "stage2_samples_per_s_vs_smolvla": (">=", 20.0), "p99_step_vs_low_level_median": ("<=", 2.0),
                 "low_level_vs_modules_floor": ("<=", 1.15)}
ALL_POLICIES = ("hiervla", "smolvla", "diffusion_ddim10", "diffusion_ddpm100", "pi05")


def make_plan(quick: bool, tiny: bool) -> dict:
    """How many steps/batches each measurement times. Values: {n_action_steps: timed backbone calls}."""
    if tiny:
        base = dict(warmup_chunks=1, train_iters=2, train_warmup=1, train_batch=2, episode_len=300)
        return {"smolvla": {**base, "chunks": {1: 3, 10: 2}}, "diffusion_ddim10": {**base, "chunks": {1: 3, 10: 2}},
                "diffusion_ddpm100": {**base, "chunks": {1: 2}, "train_iters": 0},
                "hiervla": {**base, "horizons": [5, 10], "horizons_timed": 3, "n_action_steps": [1, 10],
                            "floor_iters": 3, "cache_frames": 8, "prefetch_steps": 2, "profile": False}}
    base = dict(warmup_chunks=1, train_warmup=1, train_batch=8, episode_len=300)
    if quick:
        return {"smolvla": {**base, "chunks": {1: 5, 10: 3}, "train_iters": 2},
                "diffusion_ddim10": {**base, "chunks": {1: 5, 10: 3}, "train_iters": 3},
                # DDPM-100 is ~29 s per call here: no warm-up in --quick (it runs right after DDIM, whose UNet
                # has the same shapes, so kernels and allocator are already warm).
                "diffusion_ddpm100": {**base, "chunks": {1: 2}, "train_iters": 0, "warmup_chunks": 0},
                "hiervla": {**base, "horizons": [5, 10, 20, 50], "horizons_timed": 3, "n_action_steps": [1, 10],
                            "interleaved_rounds": 30, "train_iters": 10, "floor_iters": 100, "floor_vlm_iters": 20,
                            "cache_frames": 16,
                            "prefetch_steps": 9}}
    return {"smolvla": {**base, "chunks": {1: 20, 10: 10}, "train_iters": 5},
            "diffusion_ddim10": {**base, "chunks": {1: 20, 10: 10}, "train_iters": 8},
            "diffusion_ddpm100": {**base, "chunks": {1: 5, 10: 3}, "train_iters": 0},
            "hiervla": {**base, "horizons": [5, 10, 20, 50], "horizons_timed": 6, "n_action_steps": [1, 10],
                        "interleaved_rounds": 60, "train_iters": 30, "floor_iters": 200, "floor_vlm_iters": 40,
                        "cache_frames": 64,
                        "prefetch_steps": 9}}


def _get(d: dict, *path, default=None):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return default
        d = d[p]
    return d


def compute_ratios(res: dict) -> dict:
    """The three target ratios (+ mean-based companions). Missing inputs give None, never a made-up number."""
    pol = res["policies"]
    # SmolVLA timed in the same rounds as HierVLA when available (older JSONs: its own episode)
    smol_step = (_get(pol, "hiervla", "interleaved", "peers", "smolvla,n_action_steps=1")
                 or _get(pol, "smolvla", "inference", "n_action_steps=1"))
    hier_step = _get(pol, "hiervla", "inference", "H=10,n_action_steps=1")
    floor = _get(pol, "hiervla", "floor", "H=10")
    smol_train = _get(pol, "smolvla", "training", "samples_per_s")
    hier_inf = _get(pol, "hiervla", "inference", default={}) or {}
    prefetch = next((v for k, v in hier_inf.items() if k.startswith("H=10,n_action_steps=1,prefetch=")
                     and not k.endswith(",prefix")), None)
    parts = _get(pol, "hiervla", "floor_parts", default={}) or {}
    by_attention = _get(pol, "hiervla", "floor_parts_by_attention", default={}) or {}
    hier_train = _get(pol, "hiervla", "training", "stage2_cached", "samples_per_s")

    def div(a, b):
        return a / b if a is not None and b else None

    ratios = {
        "step_latency_vs_smolvla": div(_get(hier_step or {}, "median_s"), _get(smol_step or {}, "median_s")),
        "step_latency_vs_smolvla_mean": div(_get(hier_step or {}, "mean_s"), _get(smol_step or {}, "mean_s")),
        "step_latency_vs_floor": div(_get(hier_step or {}, "mean_s"), _get(floor or {}, "floor_s")),
        "step_latency_vs_floor_median": div(_get(hier_step or {}, "median_s"), _get(floor or {}, "floor_s")),
        "stage2_samples_per_s_vs_smolvla": div(hier_train, smol_train),
        "p99_step_vs_low_level_median": div(_get(prefetch or {}, "p99_s"),
                                            _get(pol, "hiervla", "interleaved", "probes", "low_level", "median")
                                            or _get(parts, "low_level", "median")),
        "low_level_vs_modules_floor": div(_get(parts, "low_level", "median"), parts.get("modules_floor_s")),
        # Both sides timed on one policy in the same rounds when available (older JSONs: two separate floors).
        "low_level_prefix_vs_full": div(_get(parts, "attention_ab", "prefix", "median"),
                                        _get(parts, "attention_ab", "full", "median")) if parts.get("attention_ab")
        else div(_get(by_attention, "prefix", "low_level", "median"), _get(by_attention, "full", "low_level", "median")),
    }
    ratios["statistics"] = {
        "step_latency_vs_smolvla": "median per-step latency, HierVLA (skill_horizon=10, n_action_steps=1) / "
                                   "SmolVLA (n_action_steps=1), the two loops timed in turn in the same rounds",
        "step_latency_vs_smolvla_mean": "same, mean per-step latency (amortised VLM cost)",
        "step_latency_vs_floor": "HierVLA mean per-step latency / (low-level mean + VLM mean / skill_horizon), "
                                 "the low-level call and the VLM query timed alone between the loop's rounds",
        "step_latency_vs_floor_median": "HierVLA median per-step latency / the same floor",
        "stage2_samples_per_s_vs_smolvla": "HierVLA stage-2 (skill cache) training samples/s / SmolVLA's, "
                                           "batch 8, mean over timed optimizer steps",
        "p99_step_vs_low_level_median": "p99 per-step latency with skill prefetch on (skill_horizon=10, "
                                        "n_action_steps=1) / median low-level call timed alone between the loop's rounds",
        "low_level_vs_modules_floor": "median low-level call / sum of the medians of its modules timed alone "
                                      "(waypoint decoder, conditioning incl. wrist encoder, all denoiser steps), "
                                      "interleaved in one loop",
        "low_level_prefix_vs_full": "median low-level call with prefix attention (conditioning cached across "
                                    "Euler steps) / with full attention, same weights, alternated in the "
                                    "same rounds",
    }
    ratios["targets"] = {k: f"{op} {v}" for k, (op, v) in RATIO_TARGETS.items()}
    met = {}
    for k, (op, v) in RATIO_TARGETS.items():
        x = ratios.get(k)
        met[k] = None if x is None else bool(x <= v if op == "<=" else x >= v)
    ratios["targets_met"] = met
    return ratios


def run(args) -> dict:
    from lerobot_hiervla.bench import baselines as B
    from lerobot_hiervla.bench.timing import cpu_busy_cores, machine_info, max_rss_mb, set_threads, use_device

    def log(msg: str):
        print(msg, flush=True)

    device = use_device(args.device)
    threads = set_threads(args.threads)
    skip = {s.strip() for s in (args.skip or "").split(",") if s.strip()}
    unknown = skip - set(ALL_POLICIES)
    if unknown:
        raise SystemExit(f"--skip: unknown {sorted(unknown)}; choose from {ALL_POLICIES}")
    plan = make_plan(args.quick, args.tiny)
    image_size = 64 if args.tiny else 256
    features = B.lerobot_features(image_size=image_size, n_cams=2, state_dim=8, action_dim=7)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="hiervla-bench-"))
    vlm = B.ensure_vlm_folder(work / ("tiny_vlm" if args.tiny else "smolvlm2_500m_config"), tiny=args.tiny)
    res: dict = {
        # Sampled before any model is built: others' work alone.
        "machine": {**machine_info(), "cpu_busy_cores_start": cpu_busy_cores()},
        "settings": {"quick": args.quick, "tiny": args.tiny, "dtype": args.dtype, "device": device.type, **threads,
                     "batch_size": 1,
                     "cameras": f"2 x {image_size}x{image_size}", "state_dim": 8, "action_dim": 7,
                     "vlm": "tiny SmolVLM (smoke test)" if args.tiny else
                            "SmolVLM2-500M architecture, random init, first 16 LM layers",
                     "plan": {k: {kk: (dict((str(a), b) for a, b in vv.items()) if isinstance(vv, dict) else vv)
                                  for kk, vv in v.items()} for k, v in plan.items()},
                     "started": time.strftime("%Y-%m-%d %H:%M:%S")},
        "policies": {}, "skipped": {},
    }
    t_all = time.perf_counter()

    def save_partial():  # a long run killed half-way still leaves every finished section on disk
        if args.json:
            res["ratios"] = compute_ratios(res)
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(_finite_or_none({**res, "partial": True}), indent=2))

    # HierVLA first: its numbers are the point, so a later baseline failure can't lose them.
    if "hiervla" not in skip:
        log("== HierVLA")
        try:
            from lerobot_hiervla.bench.hiervla import bench_hiervla

            # SmolVLA at n_action_steps=1 runs in the same rounds as HierVLA's headline settings (their ratio)
            peer = None if "smolvla" in skip else (lambda: B.smolvla_runner(vlm, features, tiny=args.tiny,
                                                                              dtype=args.dtype))
            res["policies"]["hiervla"] = bench_hiervla(vlm, features, plan["hiervla"], dtype=args.dtype,
                                                       tiny=args.tiny, workdir=work, log=log, peer=peer)
        except ImportError as e:
            res["skipped"]["hiervla"] = f"HierVLA policy not importable: {e}"
            log(f"  skipped: {e}")
        save_partial()
    if "smolvla" not in skip:
        log("== SmolVLA")
        res["policies"]["smolvla"] = B.bench_smolvla(vlm, features, plan["smolvla"], dtype=args.dtype,
                                                     tiny=args.tiny, log=log)
        save_partial()
    if "diffusion_ddim10" not in skip:
        log("== Diffusion Policy, DDIM 10 steps")
        res["policies"]["diffusion_ddim10"] = B.bench_diffusion(features, plan["diffusion_ddim10"], "DDIM", 10,
                                                                dtype=args.dtype, tiny=args.tiny, log=log)
        save_partial()
    if "diffusion_ddpm100" not in skip:
        log("== Diffusion Policy, DDPM 100 steps")
        res["policies"]["diffusion_ddpm100"] = B.bench_diffusion(features, plan["diffusion_ddpm100"], "DDPM",
                                                                 None, dtype=args.dtype, tiny=args.tiny, log=log)
    res["skipped"]["pi05"] = "skipped by --skip" if "pi05" in skip else B.PI05_SKIP_REASON
    if device.type == "cpu":
        res["skipped"]["gpu"] = ("--device cpu: the CUDA paths (CUDA-synchronised timing, torch.compile with CUDA "
                                 "graphs for the low level) were not measured")
    res["total_wall_s"] = round(time.perf_counter() - t_all, 1)
    res["machine"]["load_avg_1m_end"] = round(os.getloadavg()[0], 2)
    warn = busy_warning(start_busy(res["machine"]), res["machine"]["load_avg_1m_end"], args.threads)
    if warn:
        res["warnings"] = [warn]
        log("WARNING: " + warn)
    res["process_max_rss_mb"] = round(max_rss_mb(), 1)
    res["ratios"] = compute_ratios(res)
    return res


def start_busy(machine: dict) -> float:
    """Others' load when the run started: busy cores sampled just before it (older JSONs: 1-min load)."""
    busy = machine.get("cpu_busy_cores_start")
    return busy if busy is not None else (machine.get("load_avg_1m") or 0)


def busy_warning(load_start: float, load_end: float, threads: int) -> str | None:
    """Other work on the cores? `load_start` is others' alone (busy cores sampled just before the run, so a
    run that has just ended does not count); the end's 1-min load includes this run's own `threads` busy
    threads, so only what exceeds them counts."""
    cores = os.cpu_count() or 1
    others = max(load_start, load_end - threads)
    if others > 0.5 * cores:
        return (f"machine busy: others' load up to {others:.2f} on {cores} cores ({load_start} cores busy at the "
                f"start; 1-min load {load_end} at the end incl. this run's {threads} threads); contended timings "
                "are inflated (small kernels worst), so re-run on a quiet machine before quoting numbers")
    return None


def _finite_or_none(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hiervla-bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="few steps per setting (minutes on a 2-core CPU)")
    p.add_argument("--json", metavar="PATH", help="write every number here (top-level 'ratios' included)")
    p.add_argument("--plot", metavar="PATH", help="PNG of per-step latency vs skill_horizon")
    p.add_argument("--doc", metavar="PATH", help="write the markdown report (e.g. docs/benchmarks.md)")
    p.add_argument("--dtype", choices=("fp32", "bf16"), default="fp32",
                   help="bf16: HierVLA's inference_dtype=bfloat16, autocast for the baselines")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="cuda: models on the GPU, every timed call CUDA-synchronised, plus the low level under "
                        "torch.compile with CUDA graphs")
    p.add_argument("--skip", default="", help=f"comma list among {','.join(ALL_POLICIES)}")
    p.add_argument("--tiny", action="store_true", help="toy-size models (harness smoke test; numbers meaningless)")
    p.add_argument("--workdir", help="where the VLM config folder and stage-1 checkpoint go (default: a temp dir)")
    p.add_argument("--from-json", metavar="PATH", help="measure nothing: rebuild --doc/--plot from a saved --json")
    args = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    if args.from_json:
        res = json.loads(Path(args.from_json).read_text())
        res["ratios"] = compute_ratios(res)
        m = res.get("machine", {})
        warn = busy_warning(start_busy(m), m.get("load_avg_1m_end") or 0,
                            res.get("settings", {}).get("torch_num_threads", args.threads))
        res["warnings"] = [warn] if warn else []
    else:
        res = _finite_or_none(run(args))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
        print(f"wrote {args.json}")
    if args.plot:
        from lerobot_hiervla.bench.report import plot_latency_vs_horizon

        plot_latency_vs_horizon(res, args.plot)
        print(f"wrote {args.plot}")
    from lerobot_hiervla.bench.report import markdown_report

    md = markdown_report(res, plot_path=args.plot, doc_path=args.doc)
    if args.doc:
        Path(args.doc).parent.mkdir(parents=True, exist_ok=True)
        Path(args.doc).write_text(md)
        print(f"wrote {args.doc}")
    print(json.dumps({k: v for k, v in res["ratios"].items() if k not in ("statistics",)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
