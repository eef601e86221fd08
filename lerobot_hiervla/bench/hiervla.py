"""Time HierVLA through its real API: closed-loop `select_action`, its floor, and stage-2 `forward`.

Shapes as in `baselines`: cameras (B,3,256,256) in [0,1], state (B,8), actions (B,10,7), B = 1 at inference
and 8 in training. The VLM is the SmolVLM2-500M architecture (random init, first 16 LM layers), the same
backbone and layer count SmolVLA uses.

What is measured, all with the policy's own pre/post-processors (`make_hiervla_pre_post_processors`):
  * closed loop, per skill_horizon H in `plan["horizons"]` (n_action_steps=1) plus H=10 with
    n_action_steps=10, H=10 with `inference_dtype="bfloat16"` (fast path) and H=1 (the VLM-every-step
    loop the coarse rate is compared with): warm-up = one horizon, timed = `horizons_timed` horizons;
  * the headline settings at H=10, n_action_steps=1 (plain, skill prefetch, prefix attention, both) and
    SmolVLA at n_action_steps=1, timed in turn in the same rounds (one horizon each per round), with the
    low-level call and the VLM query timed alone between rounds: their ratios share the machine's load;
  * the floor: the policy's own low-level call (`_low_level_chunk`: waypoint decoder + wrist encoder +
    Euler steps) and its own VLM query (`_query_skill`: VLM + skill encoder), each timed alone;
  * stage 2 (`stage="control"`, high level frozen from a stage-1 checkpoint saved here) on a synthetic
    LeRobot dataset written here: the first pass building the skill cache, a cache hit, training with the
    cache, and (fast-path baseline) training with the frozen VLM run on every batch instead of the cache.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from pathlib import Path

import torch

from lerobot_hiervla.bench.baselines import (
    closed_loop,
    dummy_stats,
    interleaved_closed_loops,
    make_observations,
    train_loop,
)
from lerobot_hiervla.bench.timing import PeakRSS, bench_device, param_count, summarize, time_calls


def hiervla_config(vlm_folder, features, skill_horizon: int = 10, n_action_steps: int = 1, stage: str = "skill",
                   tiny: bool = False, **overrides):
    """`HierVLAConfig` at benchmark size (tiny: the toy VLM, 4 LM layers, small low level)."""
    from lerobot_hiervla.configuration_hiervla import HierVLAConfig

    inputs, outputs = features
    extra = dict(num_vlm_layers=4, skill_encoder_dim=32, skill_encoder_heads=2, skill_dim=16,
                 low_level_dim=32, low_level_layers=1, low_level_heads=2, wrist_image_size=32,
                 waypoint_hidden_dim=32, skill_cache_batch_size=4) if tiny else dict(num_vlm_layers=16)
    extra.update(overrides)
    return HierVLAConfig(vlm_model_name=str(vlm_folder), load_vlm_weights=False, skill_horizon=skill_horizon,
                         n_action_steps=n_action_steps, chunk_size=10, stage=stage, device=str(bench_device()),
                         input_features=dict(inputs), output_features=dict(outputs), **extra)


def build_hiervla(cfg, dataset_stats=None, dataset_meta=None):
    """`(policy, preprocessor, postprocessor, build_s)` for a `HierVLAConfig`."""
    from lerobot_hiervla.modeling_hiervla import HierVLAPolicy
    from lerobot_hiervla.processor_hiervla import make_hiervla_pre_post_processors

    t0 = time.perf_counter()
    policy = HierVLAPolicy(cfg, dataset_stats=dataset_stats, dataset_meta=dataset_meta)
    policy.eval()
    pre, post = make_hiervla_pre_post_processors(cfg, dataset_stats)
    return policy, pre, post, time.perf_counter() - t0


def _episode(policy, pre, post, obs, h: int, n_act: int, plan: dict) -> dict:
    """Closed loop: warm-up one horizon, time `horizons_timed` horizons (>= 3 H), VLM calls counted."""
    period = max(h, n_act)
    n_steps = plan["horizons_timed"] * period
    policy.reset_counters()
    r = closed_loop(policy, pre, post, obs, n_steps=n_steps, n_warmup=period, dtype="fp32",
                    counter=lambda: policy.vlm_calls, period=h, episode_len=plan["episode_len"])
    r["vlm_calls_per_episode"] = r["backbone_calls_per_episode"]
    # policy counters over the whole episode (warm-up + timed steps)
    r["vlm_calls_episode"], r["low_level_calls_episode"] = policy.vlm_calls, policy.low_level_calls
    r["skill_horizon"], r["n_action_steps"], r["inference_dtype"] = h, n_act, policy.config.inference_dtype
    return r


def _module_calls(policy, batch, k: int) -> dict[str, Callable[[], object]]:
    """The modules one low-level call runs, each callable alone on the inputs the call would give it:
    waypoint decoder, conditioning (wrist encoder + token projections), and the denoiser's work over all
    Euler steps (full attention: the whole sequence per step; prefix: the conditioning cache once, then the
    suffix per step). What they leave out is the call's own glue: history stacking, noise, Euler updates."""
    episode, cfg, low = policy.episode, policy.config, policy.low_level
    history = torch.stack(list(episode.history), dim=1)  # (B, h, F)
    state = history[:, -1]
    dev = state.device
    k_t = torch.full((state.shape[0],), k, dtype=torch.long, device=dev)
    waypoints = policy.waypoint_decoder(episode.z, history, k_t, cfg.waypoint_query_times)
    cond = low.condition(batch[cfg.wrist_camera_key], state, k_t, waypoints, z=episode.z)
    x = torch.randn(state.shape[0], cfg.chunk_size, cfg.action_dim, device=dev)
    times = [torch.full((state.shape[0],), 1.0 - i / cfg.num_denoise_steps, device=dev)
             for i in range(cfg.num_denoise_steps)]
    net = low.denoiser

    def denoise():
        if net.attention == "prefix":
            cache = net.prefix_cache(cond)
            return [net.forward_cached(cache, x, t) for t in times]
        return [net(cond, x, t) for t in times]

    return {"waypoint_decoder": lambda: policy.waypoint_decoder(episode.z, history, k_t, cfg.waypoint_query_times),
            "condition": lambda: low.condition(batch[cfg.wrist_camera_key], state, k_t, waypoints, z=episode.z),
            "denoiser": denoise}


def measure_floor(policy, pre, obs, n_iters: int, with_vlm: bool = True, vlm_iters: int | None = None,
                  attention_ab: bool = False) -> dict:
    """Low-level call, its modules and the VLM query, each timed alone on a warmed-up policy, interleaved
    (one of each per round, so all see the same machine load). Seconds: median/p90/p99/mean/min/max.

    `modules_floor_s` is the sum of the modules' medians: what the low-level call would cost with no glue.
    The VLM query (seconds on a CPU) is timed in the first `vlm_iters` rounds only (default: all).
    `attention_ab`: each round also times the same low-level call with the denoiser switched to full and to
    prefix attention (same weights; only the cost is compared), as `attention_ab` {full, prefix}.
    """
    batch = pre(obs[0])
    with torch.inference_mode():
        policy.reset()
        policy.select_action(pre(obs[0]))  # sets z and the state history, as inside an episode
        modules = _module_calls(policy, batch, 1)
        policy._low_level_chunk(batch, 1), policy._query_skill(batch)  # warm-up
        for fn in modules.values():
            fn()
        net, own_attention = policy.low_level.denoiser, policy.low_level.denoiser.attention
        ll, vlm, parts = [], [], {name: [] for name in modules}
        ab = {"full": [], "prefix": []} if attention_ab else {}
        vlm_iters = n_iters if vlm_iters is None else min(vlm_iters, n_iters)
        try:
            for i in range(n_iters):
                ll += time_calls(lambda _: policy._low_level_chunk(batch, 1), 1, n_warmup=0)
                for name, fn in modules.items():
                    parts[name] += time_calls(lambda _: fn(), 1, n_warmup=0)
                for attention in (("full", "prefix") if i % 2 == 0 else ("prefix", "full")) if ab else ():
                    net.attention = attention  # alternate the order so neither side always runs first
                    ab[attention] += time_calls(lambda _: policy._low_level_chunk(batch, 1), 1, n_warmup=0)
                net.attention = own_attention
                if with_vlm and i < vlm_iters:
                    vlm += time_calls(lambda _: policy._query_skill(batch), 1, n_warmup=0)
        finally:
            net.attention = own_attention
        tok = time_calls(lambda i: pre(obs[i % len(obs)]), max(20, n_iters), n_warmup=2)
    part_stats = {name: summarize(xs).to_dict() for name, xs in parts.items()}
    out = {"low_level": summarize(ll).to_dict(), "vlm": summarize(vlm).to_dict() if vlm else None,
           "preprocessor": summarize(tok).to_dict(), "modules": part_stats,
           "modules_floor_s": sum(p["median"] for p in part_stats.values()),
           "low_level_attention": own_attention, "iters": n_iters, "vlm_iters": vlm_iters if with_vlm else 0}
    if ab:
        out["attention_ab"] = {k: summarize(v).to_dict() for k, v in ab.items()}
    return out


def profile_low_level(policy, pre, obs, n_calls: int = 10, rows: int = 15) -> str:
    """torch.profiler's top operators (by self CPU time) over `n_calls` low-level calls, as a text table."""
    from torch.profiler import ProfilerActivity, profile

    batch = pre(obs[0])
    with torch.inference_mode():
        policy.reset()
        policy.select_action(pre(obs[0]))
        policy._low_level_chunk(batch, 1)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(n_calls):
                policy._low_level_chunk(batch, 1)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def _stage2_data(work: Path, n_frames: int, image_size: int, batch_size: int, chunk: int, n_batches: int):
    """A synthetic LeRobot dataset (2 episodes) and `n_batches` training batches collated into memory."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_hiervla.synthetic import make_synthetic_libero_dataset

    root = work / f"synthetic_{n_frames}_{image_size}"
    repo = "local/hiervla_bench"
    if not (root / "meta" / "info.json").exists():
        make_synthetic_libero_dataset(root, repo_id=repo, episodes=2, frames=n_frames // 2, image_size=image_size)
    ds = LeRobotDataset(repo, root=root, delta_timestamps={"action": [i / 20 for i in range(chunk)]})
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, drop_last=True,
                                         generator=torch.Generator().manual_seed(0))
    batches = []
    while len(batches) < n_batches:
        for b in loader:
            batches.append(b)
            if len(batches) == n_batches:
                break
    return ds, batches


@torch.no_grad()
def _frozen_skill(policy, batch):
    return policy._skill(batch)


def bench_stage2(vlm_folder, features, plan: dict, tiny: bool, work: Path, log: Callable) -> dict:
    """Stage-1 checkpoint -> stage-2 policy with the skill cache -> training throughput with/without it."""
    from lerobot_hiervla.skill_cache import SkillCache

    img = features[0]["observation.images.image"].shape[-1]
    ds, batches = _stage2_data(work, plan["cache_frames"], img, plan["train_batch"], 10, n_batches=2)
    stats, meta = ds.meta.stats, ds.meta
    ckpt = work / "stage1_checkpoint"
    if not (ckpt / "model.safetensors").exists():
        s1 = build_hiervla(hiervla_config(vlm_folder, features, 10, tiny=tiny), stats, meta)[0]
        s1.save_pretrained(ckpt)
        del s1
        gc.collect()
    cfg = hiervla_config(vlm_folder, features, 10, stage="control", tiny=tiny, skill_checkpoint=str(ckpt),
                         use_skill_cache=True, skill_cache_dir=str(work / "skill_cache"))
    for old in (work / "skill_cache").glob("*.safetensors"):
        old.unlink()  # time a cold first pass every run
    policy, pre, _post, build_s = build_hiervla(cfg, stats, meta)
    out = {"build_s": round(build_s, 2), **param_count(policy), "dataset_frames": len(ds)}
    # First training step builds the cache lazily (one VLM pass over every frame), later ones reuse it.
    with PeakRSS() as mem:
        t0 = time.perf_counter()
        first = train_loop(policy, pre, batches[:1], n_iters=1, n_warmup=0)
        first_s = time.perf_counter() - t0
    cache = policy._skill_cache
    out["cache_build"] = {"first_step_incl_cache_build_s": first_s, "frames": len(ds),
                          "s_per_frame": first_s / len(ds), "path": str(cache.path) if cache else None,
                          **mem.to_dict()}
    t0 = time.perf_counter()
    SkillCache.build_or_load(policy, meta, stats)  # same key -> read back from disk
    out["cache_hit_s"] = time.perf_counter() - t0
    del first
    cached = train_loop(policy, pre, batches, plan["train_iters"], plan["train_warmup"])
    log(f"  hiervla stage 2 (skill cache): {cached['samples_per_s']:.2f} samples/s; cache first pass "
        f"{first_s:.1f}s for {len(ds)} frames, hit {out['cache_hit_s']*1e3:.0f} ms")
    # The fast path's baseline: the frozen high level run on every batch (what stage 2 would cost without
    # the cache, which it requires), swapped in for the cache lookup on this instance only.
    policy._control_skill = lambda batch: (_frozen_skill(policy, batch), policy.sample_control_k(batch["index"]))
    nocache = train_loop(policy, pre, batches, plan.get("nocache_iters", 1), plan.get("nocache_warmup", 0))
    log(f"  hiervla stage 2 (no cache, VLM per batch): {nocache['samples_per_s']:.3f} samples/s")
    del policy, pre
    gc.collect()
    return {**out, "stage2_cached": cached, "stage2_no_cache": nocache}


def bench_hiervla(vlm_folder, features, plan: dict, dtype: str = "fp32", tiny: bool = False,
                  workdir: Path | None = None, log: Callable[[str], None] = print,
                  peer: Callable[[], dict] | None = None) -> dict:
    """All HierVLA numbers. `plan`: horizons, horizons_timed, n_action_steps, floor_iters, train_iters,
    train_warmup, train_batch, cache_frames, episode_len, interleaved_rounds. Returns the dict stored under
    policies.hiervla.

    The headline settings (H=10, n_action_steps=1: plain, prefetch, prefix attention, both) are timed in
    `interleaved_rounds` rounds of one horizon each, in turn with `peer()` (an `interleaved_closed_loops`
    runner, SmolVLA at n_action_steps=1 from the CLI) and with the low-level call and the VLM query timed
    alone: every ratio between them reads numbers taken under the same machine load."""
    work = Path(workdir or ".")
    inf_dtype = "bfloat16" if dtype == "bf16" else "float32"
    obs = make_observations(4, features[0], batch_size=1, seed=1)
    stats = dummy_stats(*features)
    res: dict = {"name": "HierVLA", "num_vlm_layers": 4 if tiny else 16, "inference": {}, "floor": {},
                 "fast_paths": {}}
    k = plan.get("prefetch_steps", 9)
    settings = [(h, 1, inf_dtype, {}) for h in plan["horizons"]]
    settings += [(10, n, inf_dtype, {}) for n in plan["n_action_steps"] if n != 1]
    if inf_dtype == "float32":
        settings.append((10, 1, "bfloat16", {}))
    settings.append((1, 1, inf_dtype, {}))
    # The control loop that does not wait for the VLM, and the low level that caches its conditioning.
    settings += [(10, 1, inf_dtype, {"skill_prefetch_steps": k}), (10, 1, inf_dtype, {"low_level_attention": "prefix"}),
                 (10, 1, inf_dtype, {"skill_prefetch_steps": k, "low_level_attention": "prefix"})]
    if bench_device().type == "cuda":  # the low level under torch.compile with CUDA graphs (a GPU-only fast path)
        settings += [(10, 1, inf_dtype, {"skill_prefetch_steps": k, "low_level_attention": "prefix",
                                         "compile_low_level": True, "compile_mode": "reduce-overhead"})]
    res["floor_parts_by_attention"] = {}
    headline: dict[str, tuple] = {}  # key -> (policy, pre, post): kept for the interleaved rounds below
    for h, n_act, idt, extra in settings:
        cfg = hiervla_config(vlm_folder, features, h, n_action_steps=n_act, tiny=tiny, inference_dtype=idt, **extra)
        policy, pre, post, build_s = build_hiervla(cfg, stats)
        res.setdefault("build", {"build_s": round(build_s, 2), **param_count(policy)})
        key = (f"H={h},n_action_steps={n_act}" + (",bf16" if idt != inf_dtype else "")
               + (f",prefetch={extra['skill_prefetch_steps']}" if "skill_prefetch_steps" in extra else "")
               + (",prefix" if extra.get("low_level_attention") == "prefix" else "")
               + (",compiled" if extra.get("compile_low_level") else ""))
        compiled = bool(extra.get("compile_low_level"))
        is_headline = h == 10 and n_act == 1 and idt == inf_dtype and not compiled
        if is_headline:
            headline[key] = (policy, pre, post)
        else:  # the horizon sweep and the other settings: a few horizons each, one after another
            p = dict(plan, horizons_timed=2 if h == 1 else plan["horizons_timed"])
            try:
                r = _episode(policy, pre, post, obs, h, n_act, p)
            except Exception as e:  # torch.compile / CUDA graphs can fail on a GPU stack: say so, keep the rest
                if not compiled:
                    raise
                res.setdefault("errors", {})[key] = f"{type(e).__name__}: {e}"
                log(f"  hiervla {key}: FAILED ({type(e).__name__}: {e})")
                del policy, pre, post
                gc.collect()
                continue
            r["settings"] = {"skill_prefetch_steps": cfg.skill_prefetch_steps,
                             "low_level_attention": cfg.low_level_attention}
            if compiled:
                r["settings"]["compile_low_level"] = cfg.compile_mode
            res["inference"][key] = r
            _log_steps(log, f"hiervla {key}", r)
        if is_headline and "skill_prefetch_steps" not in extra:
            full = cfg.low_level_attention == "full"  # the VLM query is the same with either low level
            floor = measure_floor(policy, pre, obs, plan["floor_iters"], with_vlm=full,
                                  vlm_iters=plan.get("floor_vlm_iters"), attention_ab=full)
            res["floor_parts_by_attention"][cfg.low_level_attention] = floor
            vlm_ms = f", VLM query {floor['vlm']['median']*1e3:.0f} ms" if floor["vlm"] else ""
            log(f"  hiervla floor parts ({cfg.low_level_attention} attention): low level "
                f"{floor['low_level']['median']*1e3:.1f} ms (modules alone {floor['modules_floor_s']*1e3:.1f} ms)"
                f"{vlm_ms}, preprocessor {floor['preprocessor']['median']*1e3:.2f} ms")
            if full:
                res["floor_parts"] = floor
            if plan.get("profile", True):
                res.setdefault("low_level_profiles", {})[cfg.low_level_attention] = {
                    "calls": 10, "table": profile_low_level(policy, pre, obs)}
        del policy, pre, post
        gc.collect()
    probes = _interleaved_headline(res, headline, obs, plan, peer, log)
    del headline
    gc.collect()
    floor = res.get("floor_parts")
    if probes.get("low_level") and probes.get("vlm"):  # timed in the same rounds as the closed loops
        ll, vlm, source = probes["low_level"]["mean"], probes["vlm"]["mean"], "interleaved probes"
    elif floor is not None:
        ll, vlm, source = floor["low_level"]["mean"], floor["vlm"]["mean"], "floor_parts"
    else:
        ll = None
    if ll is not None:
        for h in sorted({1, *plan["horizons"]}):
            res["floor"][f"H={h}"] = {"skill_horizon": h, "low_level_s": ll, "vlm_s": vlm, "floor_s": ll + vlm / h,
                                      "source": source}
    res["training"] = bench_stage2(vlm_folder, features, plan, tiny, work, log)
    res["fast_paths"] = fast_path_summary(res)
    res["fast_path_values"] = fast_path_values(res)
    return res


def _log_steps(log: Callable[[str], None], name: str, r: dict) -> None:
    log(f"  {name}: median {r['median_s']*1e3:.1f} ms  p90 {r['p90_s']*1e3:.1f}  p99 {r['p99_s']*1e3:.0f}"
        f"  max {r['max_s']*1e3:.0f}  mean {r['mean_s']*1e3:.1f} ms/step over {r['n_steps']} steps, backbone calls "
        f"{r['backbone_calls_timed']}")


def _interleaved_headline(res: dict, headline: dict, obs: list[dict], plan: dict,
                          peer: Callable[[], dict] | None, log: Callable[[str], None]) -> dict:
    """Time the headline settings (and the peer) in turn, one horizon per round; writes res["inference"][key]
    and res["interleaved"]. Returns the probes' stats: the low-level call and the VLM query (+ skill encoder)
    timed alone between rounds, on the plain setting's policy (probes advance its noise generator only)."""
    if not headline:
        return {}
    runners = {}
    for key, (policy, pre, post) in headline.items():
        h = policy.config.skill_horizon
        policy.reset_counters()
        # Warm-up: the first horizon and the next boundary step; each round then ends on a boundary step,
        # where no prefetch is pending (the next one starts at step H - K), so no query overlaps another loop.
        runners[key] = {"policy": policy, "pre": pre, "post": post, "warmup_steps": h + 1, "steps_per_round": h,
                        "period": h, "counter": (lambda p=policy: p.vlm_calls), "dtype": "fp32"}
    peer_runner = peer() if peer is not None else None
    if peer_runner is not None:
        runners[peer_runner.pop("name")] = peer_runner
    base_key = next(iter(headline))
    base, base_pre, _ = headline[base_key]
    batch = base_pre(obs[0])
    probes = {"low_level": (lambda: base._low_level_chunk(batch, 1), 1),
              "vlm": (lambda: base._compute_skill(batch), plan.get("interleaved_vlm_every", 1))}
    rounds = plan.get("interleaved_rounds", plan["horizons_timed"])
    log(f"  interleaved: {len(runners)} loops x {rounds} rounds, probes {sorted(probes)}")
    with torch.inference_mode():
        out = interleaved_closed_loops(runners, obs, rounds, probes=probes, episode_len=plan["episode_len"])
    for key, (policy, _, _) in headline.items():
        r = out["runners"][key]
        r["vlm_calls_per_episode"] = r["backbone_calls_per_episode"]
        r["skill_horizon"], r["n_action_steps"] = policy.config.skill_horizon, policy.config.n_action_steps
        r["inference_dtype"] = policy.config.inference_dtype
        r["settings"] = {"skill_prefetch_steps": policy.config.skill_prefetch_steps,
                         "low_level_attention": policy.config.low_level_attention}
        r["vlm_calls_episode"] = policy.vlm_calls  # warm-up + timed; the probes do not count
        # the low-level probe runs on the plain setting's policy, once per round
        r["low_level_calls_episode"] = policy.low_level_calls - (rounds if key == base_key else 0)
        res["inference"][key] = r
        _log_steps(log, f"hiervla {key}", r)
    if peer_runner is not None:
        _log_steps(log, list(runners)[-1], list(out["runners"].values())[-1])
    for name, p in out["probes"].items():
        log(f"  probe {name} alone: median {p['median']*1e3:.1f} ms, mean {p['mean']*1e3:.1f} ms")
    res["interleaved"] = {"rounds": rounds, "probes": out["probes"], "peers": {
        k: v for k, v in out["runners"].items() if k not in headline}}
    return out["probes"]


def fast_path_values(res: dict) -> dict:
    """The measured quantity of each fast path (see `report.PREDICTED_RANGES`); absent when not measured."""
    inf, fp, tr, out = res["inference"], res.get("floor_parts") or {}, res.get("training") or {}, {}
    h10, h1 = inf.get("H=10,n_action_steps=1"), inf.get("H=1,n_action_steps=1")
    bf, fl = inf.get("H=10,n_action_steps=1,bf16"), res.get("floor", {}).get("H=10")
    if h10 and h1:
        out["vlm_skip"] = h1["mean_s"] / h10["mean_s"]
    if h10 and bf:
        out["bf16"] = h10["mean_s"] / bf["mean_s"]
    if fp:
        out["no_retokenise"] = fp["preprocessor"]["mean"] / fp["low_level"]["mean"]
    if h10 and fl:
        out["floor_overhead"] = h10["mean_s"] / fl["floor_s"]
    if tr.get("stage2_cached") and tr.get("stage2_no_cache"):
        out["skill_cache_stage2"] = tr["stage2_cached"]["samples_per_s"] / tr["stage2_no_cache"]["samples_per_s"]
    return out


def fast_path_summary(res: dict) -> dict:
    """Measured side of each fast path, as sentences for the report (numbers only from this run)."""
    inf, fp, out = res["inference"], res.get("floor_parts") or {}, {}
    h10, h1 = inf.get("H=10,n_action_steps=1"), inf.get("H=1,n_action_steps=1")
    if h10 and h1:
        out["vlm_skip"] = (f"H=10 mean {h10['mean_s']*1e3:.0f} ms/step (median {h10['median_s']*1e3:.1f} ms) vs "
                           f"H=1 (VLM every step) mean {h1['mean_s']*1e3:.0f} ms: {h1['mean_s']/h10['mean_s']:.1f}x")
    bf = inf.get("H=10,n_action_steps=1,bf16")
    if h10 and bf:
        out["bf16"] = (f"H=10 mean {h10['mean_s']*1e3:.0f} -> {bf['mean_s']*1e3:.0f} ms/step "
                       f"({h10['mean_s']/bf['mean_s']:.2f}x); median {h10['median_s']*1e3:.1f} -> "
                       f"{bf['median_s']*1e3:.1f} ms (low level stays fp32)")
    if fp:
        out["no_retokenise"] = (f"the whole preprocessor (tokeniser included) costs {fp['preprocessor']['mean']*1e3:.2f}"
                                f" ms/step = {fp['preprocessor']['mean']/fp['low_level']['mean']*100:.1f} % of a "
                                f"{fp['low_level']['mean']*1e3:.1f} ms low-level call; it runs every step")
    fl = res.get("floor", {}).get("H=10")
    if h10 and fl:
        out["floor_overhead"] = (f"H=10 mean {h10['mean_s']*1e3:.0f} ms vs floor {fl['floor_s']*1e3:.0f} ms "
                                 f"(low level {fl['low_level_s']*1e3:.1f} + VLM {fl['vlm_s']*1e3:.0f}/10): "
                                 f"{h10['mean_s']/fl['floor_s']:.3f}x")
    tr = res.get("training") or {}
    c, n = tr.get("stage2_cached"), tr.get("stage2_no_cache")
    if c and n:
        cb = tr.get("cache_build", {})
        out["skill_cache_stage2"] = (f"{c['samples_per_s']:.2f} samples/s with the cache vs {n['samples_per_s']:.3f} "
                                     f"without ({c['samples_per_s']/n['samples_per_s']:.0f}x); one-off first pass "
                                     f"{cb.get('s_per_frame', float('nan')):.2f} s/frame, cache hit "
                                     f"{tr.get('cache_hit_s', float('nan'))*1e3:.0f} ms")
    out["inference_mode"] = "select_action is decorated with torch.inference_mode (and the harness runs under it); " \
                            "no no_grad A/B was timed"
    comp = next((v for k, v in inf.items() if k.endswith(",compiled")), None)
    out["compile_low_level"] = (f"low level under torch.compile ({comp['settings'].get('compile_low_level')}), "
                                f"prefetch + prefix: median {comp['median_s']*1e3:.2f} ms, mean "
                                f"{comp['mean_s']*1e3:.2f} ms/step ({1 / comp['mean_s']:.0f} steps/s)" if comp else
                                "not measured: it runs with --device cuda only"
                                + (f" (failed: {next(iter(res['errors'].values()))})" if res.get("errors") else ""))
    return out
