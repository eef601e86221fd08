"""Measure the scripted expert's success rate without writing datasets (no cameras: ~50 sim steps/s).

    python -m lerobot_hiervla.libero.success_table --suite libero_spatial --task-ids 0 1 2 \
        --attempts 10 --results outputs/expert_success.jsonl [--init-state-offset K] [--seed S]
    python -m lerobot_hiervla.libero.success_table --results outputs/expert_success.jsonl --table

Attempt k of a task runs the expert once from init state `offset + k` with the seed that
`hiervla-demos` would use for its first attempt there. Each result is appended to the JSONL file at
once, and a rerun skips what is already there, so the measurement can be stopped and resumed.
Rendering never changes the physics, so these outcomes are the ones the recorder gets (attempt 1).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path


def measure(suite: str, task_ids, attempts: int, results: Path, offset: int = 0, seed: int = 0) -> None:
    from lerobot_hiervla.libero.demos_cli import episode_seed
    from lerobot_hiervla.libero.recorder import TaskEnv, rollout

    results.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if results.exists():
        for line in results.read_text().splitlines():
            r = json.loads(line)
            done.add((r["suite"], r["task_id"], r["init_state_index"], r["seed"]))
    for t in task_ids:
        todo = [i for i in range(offset, offset + attempts)
                if (suite, t, i, episode_seed(seed, suite, t, i, 0)) not in done]
        if not todo:
            continue
        tenv = TaskEnv(suite, t, cameras=False)
        for i in todo:
            s = episode_seed(seed, suite, t, i, 0)
            t0 = time.perf_counter()
            ep = rollout(tenv, i, seed=s)
            rec = dict(suite=suite, task_id=t, task=tenv.description, init_state_index=i, seed=s,
                       success=ep.success, steps=ep.steps, reason=ep.reason, sim_seconds=round(ep.sim_seconds, 2),
                       wall_s=round(time.perf_counter() - t0, 2), phases=ep.log)
            with open(results, "a") as f:
                f.write(json.dumps(rec) + "\n")
            print(f"{suite} task {t} init {i}: {'ok' if ep.success else 'FAIL ' + ep.reason} "
                  f"({ep.steps} steps, {rec['wall_s']} s)", flush=True)
        tenv.close()


def table(results: Path) -> str:
    """Markdown table: suite, task, success rate (attempts), mean length of successes, sim steps/s."""
    rows = defaultdict(list)
    for line in results.read_text().splitlines():
        r = json.loads(line)
        rows[(r["suite"], r["task_id"])].append(r)
    out = ["| suite | task | instruction | success | mean length (ok) | sim steps/s |", "|---|---|---|---|---|---|"]
    for (suite, t), rs in sorted(rows.items()):
        ok = [r for r in rs if r["success"]]
        mean_len = f"{sum(r['steps'] for r in ok) / len(ok):.0f}" if ok else "-"
        sps = sum(r["steps"] for r in rs) / max(sum(r["sim_seconds"] for r in rs), 1e-9)
        out.append(f"| {suite} | {t} | {rs[0]['task']} | {len(ok)}/{len(rs)} ({100 * len(ok) / len(rs):.0f} %) "
                   f"| {mean_len} | {sps:.0f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite")
    p.add_argument("--task-ids", type=int, nargs="+")
    p.add_argument("--attempts", type=int, default=10)
    p.add_argument("--init-state-offset", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--results", type=Path, default=Path("outputs/expert_success.jsonl"))
    p.add_argument("--table", action="store_true", help="print the table of what --results holds")
    a = p.parse_args(argv)
    if a.table:
        print(table(a.results))
        return 0
    if not a.suite or a.task_ids is None:
        p.error("--suite and --task-ids are required (or --table)")
    measure(a.suite, a.task_ids, a.attempts, a.results, a.init_state_offset, a.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
