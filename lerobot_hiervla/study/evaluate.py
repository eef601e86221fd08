"""The `eval` step: `lerobot-eval` per (policy variant, task), each into its own folder, resumable.

Episode i of a task starts from LIBERO init state i, so `--eval.n_episodes=E` evaluates init states
0..E-1, which the demos never used (recording starts at `init_state_offset`). A finished (variant, task)
has `eval_info.json` and is skipped on rerun; an unfinished folder is removed and evaluated again.

Variants: `<policy>` (its final checkpoint), `<hiervla>@nas<k>` (Table II: the final HierVLA checkpoint
at `--policy.n_action_steps=k`; k=1 is the plain evaluation), `hiervla@prefetch<K>` (the final HierVLA with
`--policy.skill_prefetch_steps=K`), `hiervla@seed<S>` and `hiervla@nas<k>@seed<S>` (the sweep again at
lerobot-eval seed S, `--sweep-seeds`: the same init states with other sampling noise), `<policy>@step<N>` (an intermediate
checkpoint, for the learning curve of HierVLA and the best peer), `hiervla@ema` and `hiervla@ema@step<N>` (the
same checkpoints acting with the weight average HierVLA's stage 2 keeps, `--policy.act_with_ema=true`). The
intermediate checkpoints are evaluated coarse to fine (`coarse_to_fine`), so a study stopped part-way through its curve has points spread over the
whole run rather than only its first steps.
"""

from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lerobot_hiervla.study.ledger import Ledger, run_logged, tail
from lerobot_hiervla.study.protocol import (
    EVAL_OVERRIDES, NAS_SWEEP, Layout, Settings, base_policy, bin_path, subprocess_env,
)
from lerobot_hiervla.study.run_checkpoints import checkpoints, last_checkpoint
from lerobot_hiervla.study.train import final_run_dir

STATS_FILE = "policy_stats.json"
EMA_VARIANT = "hiervla@ema"
ACT_WITH_EMA = ["--policy.act_with_ema=true"]


def nas_flags(k: int) -> list[str]:
    """lerobot-eval's flags for n_action_steps=k (none for 1, the checkpoint's own setting)."""
    return [] if k == 1 else [f"--policy.n_action_steps={k}"]


def sweep_variant(k: int, seed: int | None = None) -> str:
    """The evaluation variant of the sweep's row k at an extra seed (None: the study's own seed)."""
    name = "hiervla" if k == 1 else f"hiervla@nas{k}"
    return name if seed is None else f"{name}@seed{seed}"


def has_weight_average(ckpt: Path) -> bool:
    """Whether a HierVLA checkpoint carries a weight average (its stage 2 trained with ema_decay > 0)."""
    config = Path(ckpt) / "config.json"
    return config.is_file() and float(json.loads(config.read_text()).get("ema_decay", 0.0)) > 0


def eval_info(layout: Layout, variant: str, task_id: int) -> dict | None:
    p = layout.eval_dir(variant, task_id) / "eval_info.json"
    return json.loads(p.read_text()) if p.is_file() else None


def task_success(info: dict) -> tuple[int, int]:
    """(successes, episodes) of a single-task eval_info.json."""
    succ = [bool(s) for t in info.get("per_task", []) for s in t["metrics"]["successes"]]
    return sum(succ), len(succ)


def curve_policies(layout: Layout, policies: list[str], task_ids) -> list[str]:
    """The policies that get a learning curve: HierVLA and the peer with the highest final success (ties: the
    order of `policies`)."""
    peers = [p for p in policies if base_policy(p) != "hiervla"]
    best = max(peers, key=lambda p: variant_success(layout, p, task_ids)[0], default=None)
    return [p for p in policies if p == "hiervla"] + ([best] if best else [])


def coarse_to_fine(steps: list[int], final: int) -> list[int]:
    """Intermediate checkpoint steps in evaluation order: each next one is the farthest (in steps) from the
    start, the final checkpoint and those already chosen (ties: the earlier step)."""
    chosen, left, order = [0, final], sorted(steps), []
    while left:
        nxt = max(left, key=lambda s: (min(abs(s - c) for c in chosen), -s))
        order.append(nxt)
        chosen.append(nxt)
        left.remove(nxt)
    return order


def variant_success(layout: Layout, variant: str, task_ids) -> tuple[int, int, int]:
    """(successes, episodes, tasks evaluated) over the tasks of `variant` evaluated so far."""
    s = n = k = 0
    for t in task_ids:
        info = eval_info(layout, variant, t)
        if info:
            a, b = task_success(info)
            s, n, k = s + a, n + b, k + 1
    return s, n, k


class Evaluator:
    def __init__(self, settings: Settings, layout: Layout, ledger: Ledger, say=print):
        self.s, self.L, self.ledger, self.say = settings, layout, ledger, say

    def command(self, policy: str, ckpt: Path, task_id: int, out: Path, extra: list[str]) -> list[str]:
        n = self.s.image_size
        # a sweep seed's job brings its own --seed
        seed = [] if any(a.startswith("--seed=") for a in extra) else [f"--seed={self.s.seed}"]
        cmd = [bin_path("lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", "--env.type=libero",
               f"--env.task={self.s.suite}", f"--env.task_ids=[{task_id}]", f"--env.observation_height={n}",
               f"--env.observation_width={n}", f"--eval.n_episodes={self.s.eval_episodes}", "--eval.batch_size=1",
               f"--output_dir={out}", *seed, *EVAL_OVERRIDES.get(base_policy(policy), []), *extra]
        if self.s.episode_length:
            cmd.append(f"--env.episode_length={self.s.episode_length}")
        return cmd

    def one(self, variant: str, policy: str, ckpt: Path, task_id: int, extra: list[str] = ()) -> dict:
        out = self.L.eval_dir(variant, task_id)
        heartbeat = out.parent / f".task{task_id}.segment.json"
        self.ledger.close_open_segment(heartbeat)
        done = eval_info(self.L, variant, task_id)
        if done:
            self.say(f"[eval] {variant} task {task_id}: done earlier, skipped")
            return done
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        log = self.L.logs / f"eval_{variant.replace('@', '_')}_task{task_id}.log"
        extra_env = {"HIERVLA_STATS_PATH": str(out / STATS_FILE)} if policy.startswith("hiervla") else {}
        if self.s.eval_workers > 1:  # parallel evaluations share the cores instead of oversubscribing them
            extra_env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // self.s.eval_workers))
        env = subprocess_env(extra_env)
        self.say(f"[eval] {variant} task {task_id}: {self.s.eval_episodes} episodes")
        rec = run_logged(self.command(policy, ckpt, task_id, out, list(extra)), log, env, self.ledger,
                         {"run": f"eval/{variant}/task{task_id}", "kind": "eval", "checkpoint": str(ckpt)}, heartbeat)
        info = eval_info(self.L, variant, task_id)
        if rec["returncode"] != 0 or info is None:
            raise RuntimeError(f"lerobot-eval failed for {variant} task {task_id} (exit {rec['returncode']}); "
                               f"log {log}:\n{tail(log)}")
        a, b = task_success(info)
        self.say(f"[eval] {variant} task {task_id}: {a}/{b} successes in {rec['wall_s']:.0f}s")
        return info

    def final_checkpoint(self, policy: str) -> Path | None:
        state = final_run_dir(self.L, policy).parent / "state.json"
        if not (state.exists() and json.loads(state.read_text()).get("done")):
            return None
        return last_checkpoint(final_run_dir(self.L, policy))

    def run_jobs(self, jobs: list[tuple]) -> None:
        """`one(*job)` for each job, `eval_workers` at a time (in order when 1); the first error is raised
        once the running evaluations have finished (each finished one is kept)."""
        if self.s.eval_workers <= 1:
            for job in jobs:
                self.one(*job)
            return
        with ThreadPoolExecutor(self.s.eval_workers) as pool:
            futures = [pool.submit(self.one, *job) for job in jobs]
        for f in futures:
            f.result()

    def run_all(self) -> list[str]:
        """Every evaluation the settings ask for; returns the names of what could not be run and why."""
        skipped = []
        ready = {}
        for p in self.s.policies:
            ckpt = self.final_checkpoint(p)
            if ckpt is None:
                skipped.append(f"{p}: not evaluated, training not finished")
                continue
            ready[p] = ckpt
        jobs = [(p, p, ckpt, t) for p, ckpt in ready.items() for t in self.s.task_ids]
        for p, ckpt in ready.items():
            if p == "hiervla" and self.s.nas_sweep:
                jobs += [(sweep_variant(k), p, ckpt, t, nas_flags(k))
                         for k in NAS_SWEEP[1:] for t in self.s.task_ids]  # k=1 is the plain evaluation
            if p == "hiervla" and self.s.prefetch_eval > 0:
                k = self.s.prefetch_eval
                jobs += [(f"{p}@prefetch{k}", p, ckpt, t, [f"--policy.skill_prefetch_steps={k}"])
                         for t in self.s.task_ids]
        wants_average = "hiervla" in ready and self.s.ema_eval
        with_average = wants_average and has_weight_average(ready["hiervla"])
        if wants_average and not with_average:
            skipped.append(f"{EMA_VARIANT}: not evaluated, the checkpoint holds no weight average (its stage 2 "
                           "trained with --policy.ema_decay=0)")
        if with_average:
            jobs += [(EMA_VARIANT, "hiervla", ready["hiervla"], t, ACT_WITH_EMA) for t in self.s.task_ids]
        if "hiervla" in ready and self.s.nas_sweep:  # the sweep again at each extra seed, one whole sweep at a time
            jobs += [(sweep_variant(k, seed), "hiervla", ready["hiervla"], t, [f"--seed={seed}", *nas_flags(k)])
                     for seed in self.s.sweep_seeds for k in NAS_SWEEP for t in self.s.task_ids]
        self.run_jobs(jobs)
        if self.s.curve:  # the best peer is known once the final evaluations are in
            jobs = []
            for p in curve_policies(self.L, list(ready), self.s.task_ids):
                found = checkpoints(final_run_dir(self.L, p))
                *inner, final = found  # steps, ascending; the last is the final checkpoint, evaluated above
                for step in coarse_to_fine(inner, final):
                    jobs += [(f"{p}@step{step}", p, found[step], t) for t in self.s.task_ids]
                    if p == "hiervla" and with_average:  # paired with the trained weights, checkpoint by checkpoint
                        jobs += [(f"{EMA_VARIANT}@step{step}", p, found[step], t, ACT_WITH_EMA)
                                 for t in self.s.task_ids]
            self.run_jobs(jobs)
        return skipped
