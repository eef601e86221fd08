"""`hiervla-quickstart` (`make quickstart`): the whole product on the embedded default, offline, on a CPU,
in minutes.

1. a tiny SmolVLM (real classes, toy size, byte-level tokenizer) written to a local folder;
2. a tiny LeRobot v3.0 dataset recorded from the real LIBERO simulator by the scripted expert
   (libero_spatial task 0, HuggingFaceVLA/libero schema);
3. stage 1 (`lerobot-train --policy.type=hiervla --policy.stage=skill`);
4. stage 2 (`--policy.stage=control --policy.skill_checkpoint=<stage 1>`), high level frozen;
5. `lerobot-eval` on the LIBERO task, printing success, VLM calls, low-level calls, per-step latency.
Every step runs the real CLI in a subprocess; each is skipped when its output already exists, so an
interrupted demo resumes (`--fresh` starts over).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

DEMO_REPO_ID = "local/hiervla_demo"
# Toy sizes: every module is the real one, only narrower, so the demo trains in seconds per stage.
TINY_POLICY_FLAGS = [
    "--policy.num_vlm_layers=2", "--policy.skill_dim=32", "--policy.skill_encoder_dim=64",
    "--policy.skill_encoder_heads=4", "--policy.waypoint_hidden_dim=64", "--policy.low_level_dim=64",
    "--policy.low_level_layers=2", "--policy.low_level_heads=4", "--policy.wrist_image_size=64",
    "--policy.tokenizer_max_length=32", "--policy.device=cpu", "--policy.scheduler_warmup_steps=5",
]


def bin_path(name: str) -> str:
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


def run(cmd: list[str], log: Path, env: dict) -> None:
    print(f"$ {' '.join(cmd)}\n  (log: {log})", flush=True)
    start = time.time()
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        tail = log.read_text().splitlines()[-30:]
        raise SystemExit(f"command failed (exit {proc.returncode}) after {time.time() - start:.0f}s:\n" + "\n".join(tail))
    print(f"  done in {time.time() - start:.0f}s", flush=True)


def train(stage: str, out: Path, vlm: Path, data: Path, steps: int, extra: list[str], env: dict, logs: Path) -> Path:
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    if ckpt.is_dir():
        print(f"[{stage}] reusing {ckpt}")
        return ckpt
    shutil.rmtree(out, ignore_errors=True)
    run([bin_path("lerobot-train"), "--policy.type=hiervla", f"--policy.stage={stage}",
         f"--policy.vlm_model_name={vlm}", *TINY_POLICY_FLAGS, *extra,
         f"--dataset.repo_id={DEMO_REPO_ID}", f"--dataset.root={data}", f"--steps={steps}", "--batch_size=8",
         "--log_freq=10", f"--save_freq={steps}", "--num_workers=2", "--wandb.enable=false",
         f"--output_dir={out}", "--seed=0"], logs / f"train_{stage}.log", env)
    return ckpt


def last_train_line(log: Path) -> str:
    lines = [ln for ln in log.read_text().splitlines() if " step:" in ln and "loss:" in ln]
    # LeRobot's log lines read "... lerobot_train.py:641 step:40 ..."; keep what follows the line number
    return lines[-1].split("ot_train.py:")[-1].split(" ", 1)[-1].strip() if lines else "(no step logged)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=".quickstart", help="work folder (default .quickstart)")
    parser.add_argument("--episodes", type=int, default=2, help="expert demonstrations to record")
    parser.add_argument("--skill-steps", type=int, default=40)
    parser.add_argument("--control-steps", type=int, default=40)
    parser.add_argument("--eval-episode-length", type=int, default=60)
    parser.add_argument("--fresh", action="store_true", help="delete --out first")
    args = parser.parse_args(argv)

    out = Path(args.out).resolve()
    if args.fresh:
        shutil.rmtree(out, ignore_errors=True)
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl"), "TOKENIZERS_PARALLELISM": "false",
           "HIERVLA_CACHE": str(out / "cache")}
    os.environ.update({k: env[k] for k in ("HF_HUB_OFFLINE", "MUJOCO_GL", "PYOPENGL_PLATFORM")})
    t0 = time.time()

    from lerobot_hiervla.libero.offline import require_libero_config

    require_libero_config()

    vlm = out / "tiny_vlm"
    if not (vlm / "config.json").is_file():
        from lerobot_hiervla.vlm_factory import build_tiny_vlm

        build_tiny_vlm(vlm)
    print(f"[1/5] tiny VLM: {vlm}")

    data = out / "data"
    run([bin_path("hiervla-demos"), "--suite", "libero_spatial", "--task-ids", "0", "--episodes-per-task",
         str(args.episodes), "--out", str(data), "--repo-id", DEMO_REPO_ID, "--seed", "0", "--no-progress"],
        logs / "demos.log", env)
    episodes = json.loads((data / "meta" / "hiervla_demos.json").read_text())["episodes"]
    lengths = [e["length"] for e in episodes]
    print(f"[2/5] LIBERO expert dataset (scripted expert, real simulator): {data}\n"
          f"      {len(episodes)} episodes of libero_spatial task 0, lengths {lengths}, 256x256 video, 8-d state")

    s1 = train("skill", out / "stage1", vlm, data, args.skill_steps, [], env, logs)
    print(f"[3/5] stage 1 (skill): {s1}\n      last log: {last_train_line(logs / 'train_skill.log')}")
    s2 = train("control", out / "stage2", vlm, data, args.control_steps, [f"--policy.skill_checkpoint={s1}"], env, logs)
    print(f"[4/5] stage 2 (control): {s2}\n      last log: {last_train_line(logs / 'train_control.log')}")

    stats_path = out / "eval_policy_stats.json"
    eval_dir = out / "eval"
    shutil.rmtree(eval_dir, ignore_errors=True)
    run([bin_path("lerobot-eval"), f"--policy.path={s2}", "--policy.device=cpu", "--env.type=libero",
         "--env.task=libero_spatial", "--env.task_ids=[0]", f"--env.episode_length={args.eval_episode_length}",
         "--env.observation_height=256", "--env.observation_width=256",  # the demos' size, not LIBERO's 360
         "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={eval_dir}", "--seed=0"],
        logs / "eval.log", {**env, "HIERVLA_STATS_PATH": str(stats_path)})
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info.get("overall", info.get("aggregated", {}))
    ep = json.loads(stats_path.read_text())["episodes"][-1]
    print("[5/5] lerobot-eval on LIBERO libero_spatial task 0 (1 episode)")
    print(f"      success: {overall.get('pc_success', 'n/a')} %   (a smoke test on {args.episodes} demos, not a result)")
    print(f"      steps: {ep['steps']}  VLM calls: {ep['vlm_calls']}  low-level calls: {ep['low_level_calls']}")
    print(f"      select_action latency per step: median {ep['median_ms']:.1f} ms, p90 {ep['p90_ms']:.1f} ms, "
          f"mean {ep['mean_ms']:.1f} ms")
    print(f"quickstart finished in {time.time() - t0:.0f}s; outputs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
