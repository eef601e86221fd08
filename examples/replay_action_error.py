"""How well does a trained policy reproduce recorded episodes? A teacher-forced replay, no simulator.

    python examples/replay_action_error.py --policy.path=<pretrained_model> --dataset.repo_id=local/hiervla_study \
        --dataset.root=<workdir>/data [--episodes-per-task 2] [--steps 100] [--json out.json]

The first `--steps` frames of the first `--episodes-per-task` episodes of each task go through
`select_action` in order, as `lerobot-eval` would feed them, but with the recorded observations. Printed per
task and pooled: the arm error against the recorded actions, the same for always-zero motion (the floor a
policy must beat), and the share of frames with the recorded gripper sign
(`lerobot_hiervla.study.replay`). Works for any LeRobot policy type (HierVLA, SmolVLA, ACT, Diffusion Policy).
The policy runs as the study evaluates it (Diffusion Policy with DDIM, 10 denoising steps) unless
`--no-eval-overrides` is given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_hiervla.study.protocol import EVAL_OVERRIDES
from lerobot_hiervla.study.replay import replay_actions


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy.path", dest="policy_path", required=True)
    p.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    p.add_argument("--dataset.root", dest="root", default=None)
    p.add_argument("--episodes-per-task", type=int, default=2)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--json", default=None)
    p.add_argument("--no-eval-overrides", action="store_true", help="replay the saved config unchanged")
    a = p.parse_args()
    policy_type = json.loads((Path(a.policy_path) / "config.json").read_text())["type"]
    overrides = [] if a.no_eval_overrides else EVAL_OVERRIDES.get(policy_type, [])
    out = replay_actions(a.policy_path, a.repo_id, a.root, episodes_per_task=a.episodes_per_task, frames=a.steps,
                         overrides=overrides, say=lambda m: print(m, flush=True))
    print({k: v for k, v in out.items() if k != "per_task"})
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
