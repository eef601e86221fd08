"""Smoke tests of the benchmark harness (`hiervla-bench`): structure and sanity, never timing thresholds."""

from __future__ import annotations

import json
import math
import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from lerobot_hiervla.bench import cli, report, timing  # noqa: E402


def _pos(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_stats_and_percentile():
    s = timing.summarize([4.0, 1.0, 3.0, 2.0, 5.0])
    assert (s.n, s.median, s.mean, s.min, s.max, s.total) == (5, 3.0, 3.0, 1.0, 5.0, 15.0)
    assert s.p90 == pytest.approx(4.6)  # numpy's linear interpolation
    assert timing.percentile([7.0], 90) == 7.0
    with pytest.raises(ValueError):
        timing.summarize([])
    calls = []
    out = timing.time_calls(calls.append, n_iters=3, n_warmup=2)
    assert calls == [-2, -1, 0, 1, 2] and len(out) == 3 and all(t >= 0 for t in out)


def test_peak_rss_sees_an_allocation():
    import torch

    with timing.PeakRSS(interval_s=0.001) as mem:
        x = torch.ones(64 * 2**20 // 4)  # 64 MiB, touched
        x += 1
        del x
    assert mem.peak_mb >= mem.start_mb > 0
    assert timing.set_threads(1)["torch_num_threads"] == 1


def test_busy_cores_see_a_busy_thread_and_the_warning_ignores_a_run_that_just_ended():
    import threading

    stop = threading.Event()

    def spin():
        while not stop.is_set():
            pass

    worker = threading.Thread(target=spin)
    worker.start()
    try:
        busy = timing.cpu_busy_cores(0.5)
    finally:
        stop.set()
        worker.join()
    assert busy is not None and 0.5 <= busy <= (os.cpu_count() or 1) + 0.05
    cores = os.cpu_count() or 1
    # A quiet start (busy cores sampled just before the run) is quiet even if the 1-min load still counts the
    # previous run; an old JSON without the sample falls back to that load.
    quiet = {"cpu_busy_cores_start": 0.05, "load_avg_1m": float(cores)}
    assert cli.start_busy(quiet) == 0.05 and cli.busy_warning(cli.start_busy(quiet), 2.0, 2) is None
    assert cli.start_busy({"load_avg_1m": float(cores)}) == float(cores)
    warn = cli.busy_warning(float(cores), 2.0, 2)
    assert warn is not None and f"{float(cores)} cores busy at the start" in warn
    assert cli.busy_warning(0.0, 2.0 + cores, 2) is not None  # others appeared during the run


def _fake_result() -> dict:
    step = lambda med, mean: {"median_s": med, "p90_s": mean * 2, "mean_s": mean, "backbone_calls_per_episode": 30,
                              "episode_len": 300, "rss_peak_mb": 100.0}
    hier_inf = {f"H={h},n_action_steps=1": step(0.03, 0.03 + 2.3 / h) for h in (5, 10, 20, 50)}
    floor = {f"H={h}": {"skill_horizon": h, "low_level_s": 0.026, "vlm_s": 2.3, "floor_s": 0.026 + 2.3 / h}
             for h in (5, 10, 20, 50)}
    train = lambda sps: {"samples_per_s": sps, "step_median_s": 8 / sps, "step_p90_s": 8 / sps, "step_mean_s": 8 / sps,
                         "trainable_params_m": 1.0, "rss_peak_mb": 1.0}
    return {"machine": timing.machine_info(), "settings": {"dtype": "fp32", "torch_num_threads": 2},
            "skipped": {"pi05": "too big"},
            "policies": {"hiervla": {"name": "HierVLA", "inference": hier_inf, "floor": floor,
                                     "training": {"stage2_cached": train(20.0), "stage2_no_cache": train(0.5)}},
                         "smolvla": {"name": "SmolVLA", "inference": {"n_action_steps=1": step(2.8, 2.8)},
                                     "training": train(0.4)}}}


def test_ratios_report_and_plot(tmp_path):
    res = _fake_result()
    r = cli.compute_ratios(res)
    assert r["step_latency_vs_smolvla"] == pytest.approx(0.03 / 2.8)
    assert r["step_latency_vs_floor"] == pytest.approx((0.03 + 0.23) / (0.026 + 0.23))
    assert r["stage2_samples_per_s_vs_smolvla"] == pytest.approx(50.0)
    assert r["p99_step_vs_low_level_median"] is None  # no prefetch setting in this result: no number
    assert r["targets_met"] == {"step_latency_vs_smolvla": True, "step_latency_vs_floor": True,
                                "stage2_samples_per_s_vs_smolvla": True, "p99_step_vs_low_level_median": None,
                                "low_level_vs_modules_floor": None}
    hier = res["policies"]["hiervla"]
    hier["inference"]["H=10,n_action_steps=1,prefetch=9"] = {**hier["inference"]["H=10,n_action_steps=1"],
                                                              "p99_s": 0.09}
    hier["floor_parts"] = {"low_level": {"median": 0.03}, "modules_floor_s": 0.025}
    r = cli.compute_ratios(res)
    assert r["p99_step_vs_low_level_median"] == pytest.approx(3.0) and r["targets_met"]["p99_step_vs_low_level_median"] is False
    assert r["low_level_vs_modules_floor"] == pytest.approx(1.2)
    del res["policies"]["smolvla"]
    r2 = cli.compute_ratios(res)  # a missing baseline gives None, not a number
    assert r2["step_latency_vs_smolvla"] is None and r2["targets_met"]["step_latency_vs_smolvla"] is None
    res = _fake_result()
    res["ratios"] = cli.compute_ratios(res)
    md = report.markdown_report(res, plot_path=str(tmp_path / "p.png"), doc_path=str(tmp_path / "b.md"))
    assert "step_latency_vs_floor" in md and "| SmolVLA | n_action_steps=1 |" in md and "![" in md
    report.plot_latency_vs_horizon(res, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_device_choice_is_checked_before_anything_is_built():
    from lerobot_hiervla.bench import timing

    try:
        if torch.cuda.is_available():
            assert timing.use_device("cuda").type == "cuda"
        else:
            with pytest.raises(SystemExit, match="torch sees no CUDA GPU"):
                timing.use_device("cuda")
        with pytest.raises(SystemExit, match="choose cpu or cuda"):
            timing.use_device("mps")
        assert timing.use_device("cpu").type == "cpu" and timing.bench_device().type == "cpu"
    finally:
        timing.use_device("cpu")


@pytest.mark.slow
def test_cli_tiny_end_to_end(tmp_path):
    """The whole harness at toy size: every policy built, stepped and trained through its real API."""
    out, png, md = tmp_path / "b.json", tmp_path / "p.png", tmp_path / "b.md"
    assert cli.main(["--tiny", "--threads", "2", "--json", str(out), "--plot", str(png), "--doc", str(md),
                     "--workdir", str(tmp_path / "work")]) == 0
    res = json.loads(out.read_text())
    assert {"machine", "settings", "policies", "ratios", "skipped"} <= set(res)
    assert res["settings"]["torch_num_threads"] == 2
    for k in ("step_latency_vs_smolvla", "step_latency_vs_floor", "stage2_samples_per_s_vs_smolvla"):
        assert _pos(res["ratios"][k]), (k, res["ratios"][k])
    pols = res["policies"]
    assert set(pols) == {"hiervla", "smolvla", "diffusion_ddim10", "diffusion_ddpm100"}
    for name, pol in pols.items():
        assert pol["inference"], name
        for setting, r in pol["inference"].items():
            # RSS is sampled per setting only when it runs alone (not in the interleaved rounds)
            for stat in ("median_s", "p90_s", "mean_s") + (() if r.get("timing") else ("rss_peak_mb",)):
                assert _pos(r[stat]), (name, setting, stat, r[stat])
            assert r["min_s"] <= r["median_s"] <= r["max_s"] and r["p90_s"] <= r["max_s"] + 1e-12
            # the timed window covers whole backbone periods, so the call count is exact
            assert r["backbone_calls_timed"] == r["n_steps"] // r["period"], (name, setting)
    hier = pols["hiervla"]
    h10 = hier["inference"]["H=10,n_action_steps=1"]
    # one VLM call per started horizon (warm-up included), one low-level call per step (the probes excluded)
    assert h10["n_steps"] >= 3 * 10 and h10["vlm_calls_episode"] == -(-(h10["n_steps"] + h10["n_warmup"]) // 10)
    assert h10["low_level_calls_episode"] == h10["n_steps"] + h10["n_warmup"]
    inter = hier["interleaved"]  # the headline settings, SmolVLA and the probes, timed in the same rounds
    smol = inter["peers"]["smolvla,n_action_steps=1"]
    assert smol["n_steps"] == inter["rounds"] == 3 and smol["backbone_calls_timed"] == 3
    assert {k: v["n"] for k, v in inter["probes"].items()} == {"low_level": 3, "vlm": 3}
    assert res["ratios"]["step_latency_vs_smolvla"] == pytest.approx(h10["median_s"] / smol["median_s"])
    assert res["ratios"]["p99_step_vs_low_level_median"] == pytest.approx(
        hier["inference"]["H=10,n_action_steps=1,prefetch=2"]["p99_s"] / inter["probes"]["low_level"]["median"])
    assert hier["floor"]["H=10"]["source"] == "interleaved probes"
    assert hier["inference"]["H=10,n_action_steps=10"]["low_level_calls_episode"] == 4
    assert set(hier["floor"]) == {"H=1", "H=5", "H=10"} and all(_pos(f["floor_s"]) for f in hier["floor"].values())
    for k in ("p99_step_vs_low_level_median", "low_level_vs_modules_floor", "low_level_prefix_vs_full"):
        assert _pos(res["ratios"][k]), (k, res["ratios"][k])
    for key, prefetch, attention in (("H=10,n_action_steps=1,prefetch=2", 2, "full"),
                                     ("H=10,n_action_steps=1,prefix", 0, "prefix"),
                                     ("H=10,n_action_steps=1,prefetch=2,prefix", 2, "prefix")):
        r = hier["inference"][key]
        assert r["settings"] == {"skill_prefetch_steps": prefetch, "low_level_attention": attention}
        assert r["p90_s"] <= r["p99_s"] <= r["max_s"] + 1e-12
        assert r["vlm_calls_episode"] == -(-(r["n_steps"] + r["n_warmup"]) // 10)  # prefetch keeps ceil(T / H)
        assert r["low_level_calls_episode"] == r["n_steps"] + r["n_warmup"]
    for attention in ("full", "prefix"):
        fp = hier["floor_parts_by_attention"][attention]
        assert set(fp["modules"]) == {"waypoint_decoder", "condition", "denoiser"}
        assert fp["modules_floor_s"] == pytest.approx(sum(m["median"] for m in fp["modules"].values()))
    ab = hier["floor_parts"]["attention_ab"]  # the prefix/full ratio's two sides, timed in the same rounds
    assert {k: v["n"] for k, v in ab.items()} == {"full": 3, "prefix": 3}
    assert res["ratios"]["low_level_prefix_vs_full"] == pytest.approx(ab["prefix"]["median"] / ab["full"]["median"])
    md_text = md.read_text()
    assert "p99 ms" in md_text and "modules, prefix attention" in md_text
    assert "denoiser switched to prefix attention" in md_text
    tr = hier["training"]
    assert _pos(tr["stage2_cached"]["samples_per_s"]) and _pos(tr["stage2_no_cache"]["samples_per_s"])
    assert tr["cache_build"]["path"] and os.path.isfile(tr["cache_build"]["path"])
    for name in ("smolvla", "diffusion_ddim10"):
        assert _pos(pols[name]["training"]["samples_per_s"]) and pols[name]["training"]["batch_size"] == 2
    assert "pi05" in res["skipped"]
    assert png.read_bytes()[:4] == b"\x89PNG" and "## Ratios" in md.read_text()
