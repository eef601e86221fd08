"""`hiervla-demos`: scripted-expert LIBERO demonstrations written as a LeRobot v3.0 dataset.

    hiervla-demos --suite libero_spatial --task-ids 0 3 7 --episodes-per-task 10 --out DIR \
        [--repo-id local/NAME] [--init-state-offset K] [--image-size N] [--workers W] [--seed S] [--max-attempts A]

Episode k of a task starts from LIBERO init state `offset + k`; when the expert fails there
`max_attempts` times (each with a new seed) the init state is reported as failed and the next unused
one is tried, until the task has its episodes or the init states run out. A rerun with the same
`--out` resumes: saved episodes are kept and only the missing ones are generated.

Python API: `generate_demos(suite, task_ids, episodes_per_task, out, ...) -> dict` (same arguments).
"""

from __future__ import annotations

import argparse
import atexit
import os
import signal
import sys
import tempfile
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from lerobot_hiervla.atomic_io import atomic_write

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
N_TASKS = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
N_INIT_STATES = 50  # every LIBERO task ships 50 init states


def episode_seed(seed: int, suite: str, task_id: int, init_state_index: int, attempt: int) -> int:
    """A stable 31-bit seed per (run seed, suite, task, init state, attempt)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(suite.encode()), task_id, init_state_index, attempt])
    return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


# ----------------------------------------------------------------------------- worker side
_ENV_CACHE: dict = {}


def close_cached_envs() -> None:
    for env in _ENV_CACHE.values():
        env.close()
    _ENV_CACHE.clear()


def _task_env(suite: str, task_id: int, image_size: int):
    from lerobot_hiervla.libero.recorder import TaskEnv

    key = (suite, task_id, image_size)
    if key not in _ENV_CACHE:
        close_cached_envs()  # one simulator per process: memory, and EGL contexts
        _ENV_CACHE[key] = TaskEnv(suite, task_id, cameras=True, image_size=image_size)
        # Registered after the renderer exists, so it runs before EGL's own exit hooks (atexit is LIFO):
        # a renderer freed after EGL is gone prints EGLError tracebacks at interpreter exit.
        atexit.register(close_cached_envs)
    return _ENV_CACHE[key]


def _savez(path: Path, arrays: dict) -> None:
    with open(path, "wb") as f:  # a file object: np.savez would add ".npz" to a path without it
        np.savez(f, **arrays)


def produce_episode(job: dict) -> dict:
    """Try the expert on one init state up to `max_attempts` times; stage a success as .npz.

    job: suite, task_id, init_state_index, seed, max_attempts, image_size, staging (folder).
    Returns the job plus success, attempts, seed (of the successful attempt), length, sim_steps,
    sim_seconds, path (staged arrays) and reasons (of failed attempts).
    """
    tenv = _task_env(job["suite"], job["task_id"], job.get("image_size", 256))
    from lerobot_hiervla.libero.recorder import rollout

    out = dict(job, success=False, attempts=0, sim_steps=0, sim_seconds=0.0, reasons=[], task=tenv.description)
    for attempt in range(job["max_attempts"]):
        s = episode_seed(job["seed"], job["suite"], job["task_id"], job["init_state_index"], attempt)
        ep = rollout(tenv, job["init_state_index"], seed=s, record=True)
        out["attempts"] = attempt + 1
        out["sim_steps"] += ep.steps + 10
        out["sim_seconds"] += ep.sim_seconds
        if ep.success:
            path = Path(job["staging"]) / f"{job['suite']}_t{job['task_id']}_i{job['init_state_index']}.npz"
            arrays = {"action": ep.actions, "observation.state": ep.states, **ep.frames}
            atomic_write(path, lambda tmp: _savez(tmp, arrays))
            out.update(success=True, seed=s, length=ep.steps, path=str(path))
            return out
        out["reasons"].append(ep.reason)
        if ep.reason.startswith("unsupported"):
            break
    return out


# ----------------------------------------------------------------------------- main side
class _DeferSigint:
    """Hold Ctrl-C / SIGTERM while an episode is being written, then re-raise: no half-written episode."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self):
        self.hit = False
        self.old = [signal.signal(s, lambda *_: setattr(self, "hit", True)) for s in self.SIGNALS]
        return self

    def __exit__(self, *exc):
        for s, old in zip(self.SIGNALS, self.old):
            signal.signal(s, old)
        if self.hit:
            raise KeyboardInterrupt
        return False


def _interrupt(*_):
    raise KeyboardInterrupt


def generate_demos(suite: str, task_ids, episodes_per_task: int, out, repo_id: str | None = None,
                   init_state_offset: int = 0, workers: int = 1, seed: int = 0, max_attempts: int = 3,
                   progress: bool = True, image_size: int = 256) -> dict:
    """Generate `episodes_per_task` successful expert episodes for each task into the dataset `out`.

    Returns a summary dict: saved (new this run), total_episodes, per_task {task_id: {...}},
    failures (init states the expert could not solve), sim_steps_per_s, s_per_saved_episode.
    """
    from lerobot_hiervla.libero.recorder import DemoWriter

    if suite not in SUITES:
        raise ValueError(f"unknown suite '{suite}'; valid: {', '.join(SUITES)}")
    task_ids = [int(t) for t in task_ids]
    bad = [t for t in task_ids if not 0 <= t < N_TASKS[suite]]
    if bad:
        raise ValueError(f"task ids {bad} not in {suite}; valid: 0..{N_TASKS[suite] - 1}")
    if image_size < 32 or image_size % 8:
        raise ValueError(f"image_size={image_size}: use a multiple of 8, >= 32 (LIBERO's public data: 256)")
    if episodes_per_task < 1 or init_state_offset < 0 or workers < 1:
        raise ValueError("episodes_per_task and workers must be >= 1, init_state_offset >= 0")
    if init_state_offset + episodes_per_task > N_INIT_STATES:
        raise ValueError(f"offset {init_state_offset} + {episodes_per_task} episodes exceeds the "
                         f"{N_INIT_STATES} init states of a LIBERO task")
    out = Path(out)
    writer = DemoWriter(out, repo_id or f"local/{out.name}", image_size=image_size)
    done, failed = writer.done_keys(), writer.failed_keys()
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging_", dir=out.parent))

    # Per task: how many episodes are still needed and which init states are left to try.
    need, candidates = {}, {}
    for t in task_ids:
        have = sum(1 for k in done if k[0] == suite and k[1] == t)
        need[t] = max(0, episodes_per_task - have)
        candidates[t] = [i for i in range(init_state_offset, N_INIT_STATES)
                         if (suite, t, i) not in done and (suite, t, i) not in failed]

    def next_job(t):
        if need[t] <= 0 or not candidates[t]:
            return None
        need[t] -= 1  # reserved; given back when the job fails
        return dict(suite=suite, task_id=t, init_state_index=candidates[t].pop(0), seed=seed,
                    max_attempts=max_attempts, image_size=image_size, staging=str(staging))

    queue = []
    for t in task_ids:
        while (j := next_job(t)) is not None:
            queue.append(j)
    total = len(queue)
    stats = dict(saved=0, failed=0, attempts=0, sim_steps=0, sim_seconds=0.0)
    per_task = {t: dict(saved=0, failed_init_states=[], attempts=0, lengths=[]) for t in task_ids}
    t_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"{suite} demos", unit="ep", dynamic_ncols=True)

    def handle(res: dict) -> None:
        t = res["task_id"]
        stats["attempts"] += res["attempts"]
        stats["sim_steps"] += res["sim_steps"]
        stats["sim_seconds"] += res["sim_seconds"]
        per_task[t]["attempts"] += res["attempts"]
        if res["success"]:
            data = dict(np.load(res["path"]))
            info = {k: res[k] for k in ("suite", "task_id", "task", "init_state_index", "seed", "attempts", "length")}
            info["init_state_offset"] = init_state_offset
            with _DeferSigint():
                writer.add(data, res["task"], info)
            os.remove(res["path"])
            stats["saved"] += 1
            per_task[t]["saved"] += 1
            per_task[t]["lengths"].append(res["length"])
            if bar is not None:
                bar.update(1)
        else:
            stats["failed"] += 1
            per_task[t]["failed_init_states"].append(res["init_state_index"])
            writer.add_failure({k: res[k] for k in ("suite", "task_id", "init_state_index", "attempts", "reasons")})
            need[t] += 1
            j = next_job(t)
            if j is not None:
                queue.append(j)
            elif bar is not None:
                bar.total -= 1
        if bar is not None:
            n_eps = stats["saved"] + stats["failed"]
            bar.set_postfix(ok=f"{stats['saved']}/{n_eps}", steps_s=f"{stats['sim_steps'] / max(stats['sim_seconds'], 1e-9):.1f}")
            bar.refresh()

    try:
        if workers == 1:
            while queue:
                handle(produce_episode(queue.pop(0)))
        else:
            ctx = get_context("spawn")  # a fresh EGL context per simulator process
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                running = set()
                while queue or running:
                    while queue and len(running) < workers:
                        running.add(pool.submit(produce_episode, queue.pop(0)))
                    finished, running = wait(running, return_when=FIRST_COMPLETED)
                    for f in finished:
                        handle(f.result())
    finally:
        if bar is not None:
            bar.close()
        for p in staging.glob("*"):
            p.unlink()
        staging.rmdir()

    wall = time.perf_counter() - t_start
    summary = dict(
        suite=suite, out=str(out), repo_id=writer.repo_id, saved=stats["saved"],
        total_episodes=len(writer.meta["episodes"]), failed_init_states=stats["failed"],
        attempts=stats["attempts"], wall_s=round(wall, 1),
        sim_steps_per_s=round(stats["sim_steps"] / max(stats["sim_seconds"], 1e-9), 2),
        s_per_saved_episode=round(wall / stats["saved"], 1) if stats["saved"] else None,
        per_task={t: dict(v, mean_length=float(np.mean(v["lengths"])) if v["lengths"] else None)
                  for t, v in per_task.items()},
    )
    for v in summary["per_task"].values():
        v.pop("lengths")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hiervla-demos", description=__doc__.splitlines()[0])
    p.add_argument("--suite", required=True, help=f"one of {', '.join(SUITES)}")
    p.add_argument("--task-ids", type=int, nargs="+", required=True, help="task indices within the suite")
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed when it exists)")
    p.add_argument("--repo-id", default=None, help="dataset repo id (default local/<out folder name>)")
    p.add_argument("--init-state-offset", type=int, default=0,
                   help="skip the first K init states (keep them for evaluation)")
    p.add_argument("--image-size", type=int, default=256,
                   help="square size of both cameras (default 256, the public schema; 128 = LIBERO's original)")
    p.add_argument("--workers", type=int, default=1, help="simulator processes in parallel")
    p.add_argument("--seed", type=int, default=0, help="expert seed (speed, offsets, pauses)")
    p.add_argument("--max-attempts", type=int, default=3, help="expert tries per init state")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.suite not in SUITES:
        p.error(f"unknown suite '{args.suite}'; valid: {', '.join(SUITES)}")
    bad = [t for t in args.task_ids if not 0 <= t < N_TASKS[args.suite]]
    if bad:
        p.error(f"task ids {bad} not in {args.suite}; valid: 0..{N_TASKS[args.suite] - 1}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    # Stop cleanly on Ctrl-C, on `kill -INT` of a background run (whose shell ignored SIGINT) and on
    # SIGTERM (a job or machine shutting down): saved episodes stay, a rerun resumes.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        s = generate_demos(args.suite, args.task_ids, args.episodes_per_task, args.out, args.repo_id,
                           args.init_state_offset, args.workers, args.seed, args.max_attempts,
                           progress=not args.no_progress, image_size=args.image_size)
    except KeyboardInterrupt:
        print("\ninterrupted: saved episodes are kept; rerun the same command to resume", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError) as e:
        print(f"hiervla-demos: error: {e}", file=sys.stderr)
        return 2
    import json

    print(json.dumps(s, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
