"""The `report` step: `results.json` and `README.md` (tables, commands, plots) from what the workdir holds.

Only measured numbers are written: a policy, sweep point or checkpoint that was not trained or evaluated
is listed under "not run", never filled in.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
from pathlib import Path

from lerobot_hiervla.study.data import demos_command, training_records
from lerobot_hiervla.study.evaluate import (
    EMA_VARIANT, STATS_FILE, curve_policies, eval_info, sweep_variant, task_success,
)
from lerobot_hiervla.study.ledger import Ledger
from lerobot_hiervla.study.probe import PROBE_FILE, per_policy
from lerobot_hiervla.study.protocol import (
    ABLATIONS, CHANGES, EMA_DECAY, EVAL_OVERRIDES, NAS_SWEEP, SHARED_STAGE1, Layout, Settings, base_policy,
)
from lerobot_hiervla.study.divergence import diverged_runs
from lerobot_hiervla.study.train import STEAL_NOTICE, run_names, training_summary


def machine() -> dict:
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "gpu": None, "python": platform.python_version()}


def video_frames(path: str) -> int | None:
    try:
        import av

        with av.open(path) as c:
            n = c.streams.video[0].frames
            return n or sum(1 for _ in c.decode(video=0))
    except Exception:  # a missing or unreadable video: the length is simply not reported
        return None


def task_result(layout: Layout, variant: str, task_id: int) -> dict | None:
    info = eval_info(layout, variant, task_id)
    if info is None:
        return None
    succ, n = task_success(info)
    metrics = info["per_task"][0]["metrics"] if info.get("per_task") else {}
    lengths = [video_frames(p) for p in metrics.get("video_paths", [])]
    lengths = [x for x in lengths if x]
    out = {"successes": succ, "episodes": n, "success_rate": succ / n if n else None,
           "episode_successes": [bool(x) for x in metrics.get("successes", [])],
           "mean_episode_length": round(sum(lengths) / len(lengths), 1) if lengths else None,
           "episode_length_source": "rendered video frames" if lengths else None,
           "eval_s": round(info.get("overall", {}).get("eval_s", 0.0), 1)}
    stats = layout.eval_dir(variant, task_id) / STATS_FILE
    if stats.is_file():
        eps = json.loads(stats.read_text())["episodes"]
        out["vlm_calls_per_episode"] = round(sum(e["vlm_calls"] for e in eps) / len(eps), 2) if eps else None
        out["telemetry_episodes"] = len(eps)  # the policy's own per-episode record (should equal `episodes`)
        if out["mean_episode_length"] is None and eps:
            out["mean_episode_length"] = round(sum(e["steps"] for e in eps) / len(eps), 1)
            out["episode_length_source"] = "policy steps (HIERVLA_STATS_PATH)"
    return out


def variant_results(layout: Layout, variant: str, task_ids) -> dict:
    per_task = {str(t): r for t in task_ids if (r := task_result(layout, variant, t))}
    s = sum(r["successes"] for r in per_task.values())
    n = sum(r["episodes"] for r in per_task.values())
    vlm = [r["vlm_calls_per_episode"] for r in per_task.values() if r.get("vlm_calls_per_episode") is not None]
    return {"per_task": per_task, "successes": s, "episodes": n, "success_rate": s / n if n else None,
            "tasks_evaluated": len(per_task), "vlm_calls_per_episode": round(sum(vlm) / len(vlm), 2) if vlm else None}


def refunds(ledger: Ledger, run: str, state: dict) -> list[tuple[float, float]]:
    """(budget seconds when it was given, seconds) of each stretch of `run` given back: a segment cut before the
    run's first checkpoint (all of it) or after its last (the tail since that checkpoint), given once that
    segment had ended. Rebuilt from the ledger and the checkpoint times as the trainer measured them."""
    given, times, wall = [], sorted(float(t) for t in state.get("checkpoint_times", {}).values()), 0.0
    for i, rec in enumerate(ledger.budget_segments(run)):
        wall += rec["wall_s"]
        if i in state.get("refunded_segments", []):
            before = [t for t in times if t <= wall]
            given.append((wall, min(wall - before[-1], rec["wall_s"]) if before else rec["wall_s"]))
    return given


def model_time(t: float, given: list[tuple[float, float]]) -> float:
    """Budget seconds `t` less the time given back before it: the training that the checkpoint saved at `t`
    holds. A cut's lost training is in no model, so a learning curve must not count it."""
    return t - sum(s for at, s in given if at < t)


def curve(layout: Layout, ledger: Ledger, policy: str, task_ids, final: dict,
          variant: str | None = None) -> tuple[list[dict], list[int]]:
    """(points, missing): (training s, steps, success) per checkpoint evaluated on every task, and the steps of
    the intermediate checkpoints that are not, so a curve that is still being evaluated is never drawn from
    some of the tasks. `variant`: the evaluations' name when it is not the policy's (`hiervla@ema`: the same
    checkpoints acting with their weight average; `final` is then that variant's final result). Training s is
    the time in the checkpoint's model: HierVLA's includes its stage 1 up to the final stage-1 checkpoint, and
    neither counts training that cuts lost (given back, see `refunds`)."""
    runs = run_names(policy)
    offset = 0.0
    for r in runs[:-1]:
        sp = layout.run(r) / "state.json"
        st = json.loads(sp.read_text()) if sp.exists() else {}
        times = [float(t) for t in st.get("checkpoint_times", {}).values()]
        offset += model_time(max(times), refunds(ledger, r, st)) if times else st.get("wall_s", 0) - st.get(
            "refund_s", 0)
    state_p = layout.run(runs[-1]) / "state.json"
    if not state_p.exists():
        return [], []
    state = json.loads(state_p.read_text())
    given = refunds(ledger, runs[-1], state)
    points, missing = [], []
    kept = state.get("checkpoints", state.get("checkpoint_times", {}))  # a deleted checkpoint is never evaluated
    for step, t in sorted(state.get("checkpoint_times", {}).items(), key=lambda kv: int(kv[0])):
        is_last = int(step) == state.get("steps_reached")
        r = final if is_last else variant_results(layout, f"{variant or policy}@step{int(step)}", task_ids)
        if r.get("episodes") and r["tasks_evaluated"] == len(task_ids):
            points.append({"step": int(step), "train_wall_s": round(offset + model_time(t, given), 1),
                           "success_rate": r["success_rate"], "episodes": r["episodes"]})
        elif not is_last and step in kept:
            missing.append(int(step))
    return points, missing


def collect(s: Settings, layout: Layout, ledger: Ledger) -> dict:
    train_states = {}
    for e in training_records(layout, s):
        if e["task_id"] in s.task_ids:
            train_states.setdefault(str(e["task_id"]), []).append(e["init_state_index"])
    res = {"suite": s.suite, "task_ids": s.task_ids, "image_size": s.image_size, "settings": s.to_json(),
           "train_init_states": {t: sorted(v) for t, v in train_states.items()},
           "eval_init_states": list(range(s.eval_episodes)), "machine": machine(), "policies": {},
           "nas_sweep": {}, "ablations": [p for p in s.policies if p in ABLATIONS], "learning_curves": {},
           "changes_from_defaults": {k: [{"change": c, "reason": r} for c, r in v] for k, v in CHANGES.items()},
           "eval_overrides": EVAL_OVERRIDES, "not_run": []}
    for p, flags in s.policy_flags.items():
        res["changes_from_defaults"].setdefault(p, []).extend(
            {"change": f, "reason": "given with --policy-flag for this study"} for f in flags)
    finals = {p: variant_results(layout, p, s.task_ids) for p in s.policies}
    with_curve = curve_policies(layout, [p for p, r in finals.items() if r["episodes"]], s.task_ids) if s.curve else []
    for p in s.policies:
        tr = training_summary(layout, ledger, p)
        ev = finals[p]
        res["policies"][p] = {"training": tr, "train_wall_s": round(sum(r["wall_s"] for r in tr.values()), 1),
                              "train_steps": {k: v["steps"] for k, v in tr.items()}, "eval": ev,
                              "diverged_runs": [{**d, "wall_s": round(ledger.wall_s(d["run"]), 1)}
                                                for d in diverged_runs(layout, p)]}
        if not all(r["done"] for r in tr.values()):
            res["not_run"].append(f"{p}: training not finished")
        if ev["tasks_evaluated"] < len(s.task_ids):
            res["not_run"].append(f"{p}: evaluated on {ev['tasks_evaluated']}/{len(s.task_ids)} tasks")
        short = [t for t, r in ev["per_task"].items() if r.get("telemetry_episodes", r["episodes"]) != r["episodes"]]
        if short:
            res["not_run"].append(f"{p}: VLM calls per episode averaged over fewer episodes than evaluated "
                                  f"(the policy's telemetry recorded fewer) on tasks {short}")
        if base_policy(p) == "hiervla" and ev["episodes"] and ev["vlm_calls_per_episode"] is None:
            res["not_run"].append(f"{p}: VLM calls per episode not recorded (the policy wrote no {STATS_FILE})")
        pts, missing = curve(layout, ledger, p, s.task_ids, ev)
        if len(pts) > 1:
            res["learning_curves"][p] = pts
        if missing and p in with_curve:
            res["not_run"].append(f"learning curve of {p}: the checkpoints at steps {missing} are not evaluated on "
                                  "every task yet")
    if "hiervla" in s.policies:
        for k in NAS_SWEEP:
            r = res["policies"]["hiervla"]["eval"] if k == 1 else variant_results(layout, sweep_variant(k), s.task_ids)
            if r["episodes"]:
                res["nas_sweep"][str(k)] = {"success_rate": r["success_rate"], "successes": r["successes"],
                                            "episodes": r["episodes"], "vlm_calls_per_episode": r["vlm_calls_per_episode"],
                                            "per_task": {t: v["success_rate"] for t, v in r["per_task"].items()}}
            else:
                why = "off in these settings (--quick or --no-nas-sweep)" if not s.nas_sweep else "not evaluated"
                res["not_run"].append(f"hiervla n_action_steps={k}: {why}")
    if "hiervla" in s.policies and s.sweep_seeds:
        sweep_at_more_seeds(s, layout, res)
    if "hiervla" in s.policies and s.prefetch_eval > 0:
        k = s.prefetch_eval
        r = variant_results(layout, f"hiervla@prefetch{k}", s.task_ids)
        if r["episodes"]:
            res["prefetch"] = {"skill_prefetch_steps": k, "success_rate": r["success_rate"],
                               "successes": r["successes"], "episodes": r["episodes"],
                               "vlm_calls_per_episode": r["vlm_calls_per_episode"],
                               "per_task": {t: v["success_rate"] for t, v in r["per_task"].items()}}
        else:
            res["not_run"].append(f"hiervla skill_prefetch_steps={k}: not evaluated")
    if "hiervla" in s.policies and s.ema_eval:
        r = variant_results(layout, EMA_VARIANT, s.task_ids)
        if r["episodes"]:
            pts, missing = curve(layout, ledger, "hiervla", s.task_ids, r, variant=EMA_VARIANT)
            res["weight_average"] = {"decay": EMA_DECAY, "eval": r, "curve": pts}
            if len(pts) > 1:
                res["learning_curves"][EMA_VARIANT] = pts
            if missing and "hiervla" in with_curve:
                res["not_run"].append(f"learning curve of {EMA_VARIANT}: the checkpoints at steps {missing} are not "
                                      "evaluated with the weight average on every task yet")
        else:
            res["not_run"].append(f"{EMA_VARIANT} (HierVLA acting with its weight average): not evaluated")
    probe = layout.root / PROBE_FILE
    if probe.is_file():
        res["lr_probe"] = per_policy(json.loads(probe.read_text()))
    if not res["learning_curves"]:
        why = "off in these settings (--quick or --no-curve)" if not s.curve else "no intermediate checkpoints evaluated"
        res["not_run"].append(f"learning curves: {why}")
    return res


def sweep_at_more_seeds(s: Settings, layout: Layout, res: dict) -> None:
    """The n_action_steps sweep at each `--sweep-seeds` seed, and every row pooled over the seeds whose whole
    sweep is evaluated (the study's own seed included), so that each pooled row counts the same episodes."""
    full = len(s.task_ids) * s.eval_episodes

    def whole(rows: dict) -> bool:  # every row of a sweep evaluated on every task
        return all(rows.get(str(k), {}).get("episodes") == full for k in NAS_SWEEP)

    per_seed = {}
    for seed in s.sweep_seeds:
        rows = {str(k): variant_results(layout, sweep_variant(k, seed), s.task_ids) for k in NAS_SWEEP}
        per_seed[str(seed)] = {k: {"success_rate": r["success_rate"], "successes": r["successes"],
                                   "episodes": r["episodes"]} for k, r in rows.items() if r["episodes"]}
        if not whole(per_seed[str(seed)]):
            res["not_run"].append(f"hiervla n_action_steps sweep at seed {seed}: not every row evaluated on every "
                                  "task yet, so it is not pooled")
    res["nas_sweep_seeds"] = per_seed
    main = res["nas_sweep"]
    pooled_seeds = ([s.seed] if whole(main) else []) + [int(x) for x, rows in per_seed.items() if whole(rows)]
    if len(pooled_seeds) < 2:
        return
    res["nas_sweep_pooled"] = {"seeds": pooled_seeds, "rows": {}}
    for k in NAS_SWEEP:
        rows = [main[str(k)] if seed == s.seed else per_seed[str(seed)][str(k)] for seed in pooled_seeds]
        a, n = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
        res["nas_sweep_pooled"]["rows"][str(k)] = {"successes": a, "episodes": n, "success_rate": a / n}
    rates = [r["success_rate"] for r in res["nas_sweep_pooled"]["rows"].values()]
    res["nas_sweep_pooled"]["spread_points"] = round(100 * (max(rates) - min(rates)), 1)


def seed_cell(row: dict | None, full: int) -> str:
    """A row at an extra seed: its rate once every task is in; until then its count, so that a row evaluated on
    some tasks only never reads as a whole row's rate."""
    if not row:
        return "–"
    if row["episodes"] < full:
        return f"{row['successes']}/{row['episodes']} so far (of {full})"
    return pct(row["success_rate"])


def sweep_table(res: dict) -> list[str]:
    """Table II: one column per evaluation seed, then the pooled rows when there are any."""
    seeds, pooled = list(res.get("nas_sweep_seeds", {})), res.get("nas_sweep_pooled")
    main_seed = f" (seed {res['settings']['seed']})" if seeds else ""
    head = ["n_action_steps", f"success %{main_seed}", "episodes", "VLM calls / ep"] + [f"seed {x} %" for x in seeds]
    if pooled:
        head.append(f"pooled over seeds {', '.join(map(str, pooled['seeds']))}")
    full = len(res["task_ids"]) * res["settings"]["eval_episodes"]
    lines = ["", "## HierVLA, executed low-level steps per chunk (Table II style)", "",
             "| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for k, r in res["nas_sweep"].items():
        cells = [k, pct(r["success_rate"]), str(r["episodes"]), str(r["vlm_calls_per_episode"] or "–")]
        cells += [seed_cell(res["nas_sweep_seeds"][x].get(k), full) for x in seeds]
        if pooled:
            p = pooled["rows"][k]
            cells.append(f"{pct(p['success_rate'])} ({p['successes']}/{p['episodes']})")
        lines.append("| " + " | ".join(cells) + " |")
    if pooled:
        lines += ["", f"Pooled, the highest row is {pooled['spread_points']} points above the lowest."]
    return lines


def write_report(s: Settings, layout: Layout, ledger: Ledger, results_dir: Path) -> dict:
    from lerobot_hiervla.study.figures import contact_sheet, curve_plot, success_plot

    results_dir.mkdir(parents=True, exist_ok=True)
    res = collect(s, layout, ledger)
    figs = {"success": success_plot(res, results_dir / "success_per_task.png"),
            "curve": curve_plot(res, results_dir / "learning_curve.png"),
            "contact_sheet": contact_sheet(layout, s, results_dir / "hiervla_episodes.png")}
    res["figures"] = {k: v.name for k, v in figs.items() if v}
    if not figs["contact_sheet"]:
        res["not_run"].append("contact sheet: no HierVLA eval videos with both a success and a failure")
    (results_dir / "results.json").write_text(json.dumps(res, indent=1))
    (results_dir / "README.md").write_text(markdown(res, s, layout))
    return res


def probe_table(probe: dict) -> list[str]:
    lines = ["", "## Learning-rate probe (training data only)", "",
             f"Batch {probe['batch_size']}, on the {probe['train_frames']} training frames; score: {probe['score']} "
             "(lower is better, comparable within a policy only). While steps x batch stays below the training "
             "frames, it is a loss on frames new to the run, from its training episodes.", "",
             "Replay: each finished run's last checkpoint on recorded episodes, its mean arm-action error against "
             "always-zero motion's; a run that is no better than zero motion is not chosen, whatever its score.", "",
             "| policy | steps | lr | score | final loss | replay arm / zero error | wall s |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for policy, runs in probe["runs"].items():
        for lr, r in sorted(runs.items(), key=lambda kv: (kv[1]["steps"], float(kv[0]))):
            sc = "diverged" if r["diverged"] else r["loss_last_quarter"]
            best = " (chosen)" if probe.get("best", {}).get(policy) == lr else ""
            final = "–" if r["final_loss"] is None else r["final_loss"]
            rp = r.get("replay")
            replay = "–" if rp is None else (f"{rp['arm_err']} / {rp['zero_motion_err']}"
                                            + ("" if rp["beats_zero_motion"] else " (no better than zero motion)"))
            lines.append(f"| {policy} | {r['steps']} | {lr}{best} | {sc} | {final} | {replay} | {r['wall_s']:.0f} |")
    seen = [p for p, unseen in probe.get("frames_unseen", {}).items() if not unseen]
    if seen:
        lines += ["", f"{', '.join(seen)}: more samples than training frames, so the later losses are partly on "
                  "frames already trained on (they also measure memorisation)."]
    return lines


def weight_average_table(res: dict) -> list[str]:
    """The same HierVLA checkpoints acting with the trained weights and with their weight average, side by side."""
    avg, plain = res["weight_average"], res["policies"]["hiervla"]["eval"]
    trained = {p["step"]: p for p in res["learning_curves"].get("hiervla", [])}
    lines = ["", f"## HierVLA acting with its stage 2's weight average (EMA, decay {avg['decay']})", "",
             "The same checkpoints, each evaluated twice on the same init states and seeds: with the weights "
             f"training left (`hiervla`) and with the average stage 2 kept beside them (`{EMA_VARIANT}`).", "",
             "| checkpoint | trained weights % | weight average % | episodes each |", "|---|---:|---:|---:|"]
    final_step = res["policies"]["hiervla"]["train_steps"].get("hiervla/stage2")
    for p in avg["curve"]:
        if p["step"] == final_step:
            continue
        other = trained.get(p["step"])
        lines.append(f"| stage-2 step {p['step']} | {pct(other['success_rate']) if other else 'not run'} | "
                     f"{pct(p['success_rate'])} | {p['episodes']} |")
    ev = avg["eval"]
    per_task = ", ".join(f"task {t}: {plain['per_task'][t]['successes'] if t in plain['per_task'] else '–'} / "
                         f"{r['successes']}" for t, r in ev["per_task"].items())
    lines += [f"| final | {pct(plain['success_rate'])} | {pct(ev['success_rate'])} | {ev['episodes']} |", "",
              f"Final checkpoint, successes per task (trained / average): {per_task}."]
    return lines


def training_runs(res: dict) -> dict[str, dict]:
    """Each training run of the report's policies once (run name -> its summary): an ablation that shares
    HierVLA's stage 1 lists that run too, and a note about it belongs to the run, not to every policy using it."""
    runs = {}
    for r in res["policies"].values():
        for run, t in r["training"].items():
            runs.setdefault(run, t)
    return runs


def steal_notes(res: dict) -> list[str]:
    """One line per training run during which other guests took a notable share of the CPU (steal)."""
    return [f"- {run}: the hypervisor gave {100 * t['cpu_steal']:.0f} % of the machine's CPU time to other guests "
            "while it trained (steal), " + ("so its wall-clock budget bought fewer steps than the same budget on an "
                                            "idle machine." if t.get("budgeted", True) else
                                            "which made it take longer; its step count was fixed, so its model is "
                                            "what an idle machine would have trained.")
            for run, t in training_runs(res).items() if (t.get("cpu_steal") or 0) >= STEAL_NOTICE]


def pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def markdown(res: dict, s: Settings, layout: Layout) -> str:
    tasks = s.task_ids
    m = res["machine"]
    lines = [f"# HierVLA vs LeRobot's policies on LIBERO ({s.suite}, tasks {', '.join(map(str, tasks))})", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, no GPU. Images {s.image_size} px. Training: every policy from "
             f"random initialisation on the same demonstrations, "
             f"{f'a fixed {s.fixed_steps} steps per run' if s.fixed_steps else f'{s.train_minutes:g} min wall-clock each'}"
             f" (batch {s.batch_size}). Evaluation: "
             f"`lerobot-eval`, init states 0..{s.eval_episodes - 1} per task (never used for training: demos start at "
             f"init state {s.init_state_offset}).", "",
             "## Success rate (%) per task (Table I style)", "",
             "| policy | " + " | ".join(f"task {t}" for t in tasks) + " | all | episodes | train steps | train wall s | VLM calls / ep |",
             "|---|" + "---:|" * (len(tasks) + 5)]
    for p, r in res["policies"].items():
        ev = r["eval"]
        cells = [pct(ev["per_task"][str(t)]["success_rate"]) if str(t) in ev["per_task"] else "not run" for t in tasks]
        steps = " + ".join(str(v) for v in r["train_steps"].values())
        vlm = ev["vlm_calls_per_episode"] if ev["vlm_calls_per_episode"] is not None else "–"
        lines.append(f"| {p} | " + " | ".join(cells) + f" | {pct(ev['success_rate'])} | {ev['episodes']} | {steps} | "
                     f"{r['train_wall_s']:.0f} | {vlm} |")
    if not s.fixed_steps:
        lines += ["", f"Budget per policy: {60 * s.train_minutes:.0f} s. A run's first segment (a 5-40 step calibration "
                  "that ends with a checkpoint) is never cut short, so a budget below start-up + calibration is "
                  "overrun: the table shows the wall-clock actually spent."]
        for run, t in training_runs(res).items():
            if t.get("refund_s"):
                lines.append(f"- {run}: cuts lost {t['refund_s']:.0f} s of training that is in no model (after "
                             "its last checkpoint, or before its first); that time was given back and the run "
                             "resumed from its checkpoint or started again (the wall-clock above includes it).")
    lines += steal_notes(res)
    for p in res["policies"]:
        if p in SHARED_STAGE1:
            lines.append(f"- {p}: changes only the low level, so its stage 2 starts from HierVLA's own stage 1 "
                         "(hiervla/stage1, its steps and seconds counted in this row too) and trains as many "
                         "stage-2 steps as HierVLA's.")
    for p, r in res["policies"].items():
        for d in r.get("diverged_runs", []):
            changed = d["changed_flags"]
            flags = " ".join(d.get("flags") or []) if changed is None else " ".join(changed)
            again = ("to be trained again from zero with other flags (that run has not started yet)" if changed is None
                     else "trained again from zero with the flags under 'Changes from each policy's defaults'")
            lines.append(f"- {d['run']}: the training loss became non-finite at step {d['at_step']} with "
                         f"{flags or 'the flags not recorded'}; set aside and {again} (its {d['wall_s']:.0f} s are "
                         "not charged to the new run).")
    if res["nas_sweep"]:
        lines += sweep_table(res)
    if res.get("prefetch"):
        r, plain = res["prefetch"], res["policies"]["hiervla"]["eval"]
        lines += ["", "## HierVLA with skill prefetch (next skill computed K steps before the horizon ends)", "",
                  "| skill_prefetch_steps | success % | episodes | VLM calls / ep |", "|---:|---:|---:|---:|",
                  f"| 0 | {pct(plain['success_rate'])} | {plain['episodes']} | {plain['vlm_calls_per_episode'] or '–'} |",
                  f"| {r['skill_prefetch_steps']} | {pct(r['success_rate'])} | {r['episodes']} | "
                  f"{r['vlm_calls_per_episode'] or '–'} |"]
    if res.get("weight_average"):
        lines += weight_average_table(res)
    if res.get("lr_probe"):
        lines += probe_table(res["lr_probe"])
    figs = res.get("figures", {})
    for key, title in (("success", "Success per policy and task"), ("curve", "Learning curve"),
                       ("contact_sheet", "HierVLA: a successful (top) and a failed (bottom) episode")):
        if key in figs:
            lines += ["", f"## {title}", "", f"![{title}]({figs[key]})"]
            if key == "curve":
                lines += ["", "Each point is a checkpoint at the training wall-clock its model holds: HierVLA's "
                              "includes its stage 1, and training that a cut lost (given back to the budget) is not "
                              "counted."]
    lines += ["", "## Changes from each policy's defaults", ""]
    for p, changes in res["changes_from_defaults"].items():
        for c in changes:
            lines.append(f"- **{p}**: `{c['change']}`: {c['reason']}")
    lines += ["", "## Not run", ""] + [f"- {x}" for x in res["not_run"] or ["(everything the settings ask for ran)"]]
    lines += ["", "## Commands", "", "```bash", shlex.join(demos_command(s, layout))]
    seen = set()
    for rec in Ledger(layout.ledger).records():
        key = rec["run"].rsplit("/task", 1)[0] if rec.get("kind") == "eval" else (rec.get("run"), rec.get("kind"))
        if rec.get("cmd") and key not in seen and rec.get("kind") != "demos":
            seen.add(key)
            # a run set aside (`<run>.<why>-<k>`: diverged, or trained with other flags) made no reported model,
            # and a reader rerunning the list must not mistake its command for one that did
            aside = rec.get("kind") != "eval" and "." in rec["run"].rsplit("/", 1)[-1]
            lines.append(rec["cmd"] + (f"  # {rec['run']}: set aside, in no reported model" if aside else ""))
    rerun = ["hiervla-study", "--workdir", str(layout.root)]
    for p, flags in s.policy_flags.items():
        rerun += [a for f in flags for a in ("--policy-flag", f"{p}={f}")]
    lines += [f"{shlex.join(rerun)}  # runs all of the above, skipping what is done",
              "```", "", "Numbers come from `results.json`, written by `hiervla-study --steps report`."]
    return "\n".join(lines) + "\n"
