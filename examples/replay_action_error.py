"""How well does a trained policy reproduce its own training data? A teacher-forced replay, no simulator.

    python examples/replay_action_error.py --policy.path=<pretrained_model> --dataset.repo_id=local/hiervla_study \
        --dataset.root=<workdir>/data [--episodes-per-task 2] [--steps 100] [--json out.json]

The first `--steps` frames of the first `--episodes-per-task` episodes of each task go through
`select_action` in order, as `lerobot-eval` would feed them, but with the recorded observations. The
actions are then compared with the recorded ones. Output per task:
- arm: mean |predicted - recorded| over the 6 arm dimensions;
- zero: the same error for a predictor that always outputs zero motion (the floor a policy must beat);
- gripper: the share of frames where the gripper command has the recorded sign.
Works for any LeRobot policy type (HierVLA, SmolVLA, ACT, Diffusion Policy).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy.path", dest="policy_path", required=True)
    p.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    p.add_argument("--dataset.root", dest="root", default=None)
    p.add_argument("--episodes-per-task", type=int, default=2)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--json", default=None)
    a = p.parse_args()

    import lerobot_hiervla  # noqa: F401  registers the hiervla policy type
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(a.policy_path)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(a.policy_path, config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=a.policy_path)
    ds = LeRobotDataset(a.repo_id, root=a.root)
    by_task = defaultdict(list)
    for i in range(len(ds.meta.episodes)):
        ep = ds.meta.episodes[i]
        by_task[int(ds.hf_dataset[int(ep["dataset_from_index"])]["task_index"])].append(ep)
    out = {}
    for task, episodes in sorted(by_task.items()):
        arm, zero, gripper_ok, n = [], [], 0, 0
        for ep in episodes[: a.episodes_per_task]:
            policy.reset()
            start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            for idx in range(start, min(stop, start + a.steps)):
                item = ds[idx]
                obs = {k: v.unsqueeze(0) for k, v in item.items() if k.startswith("observation.")}  # (1, ...)
                obs["task"] = [item["task"]]
                with torch.inference_mode():
                    action = post(policy.select_action(pre(obs)))[0].numpy()  # (A,)
                recorded = item["action"].numpy()
                arm.append(np.abs(action[:6] - recorded[:6]).mean())
                zero.append(np.abs(recorded[:6]).mean())
                gripper_ok += int(np.sign(action[6]) == np.sign(recorded[6]))
                n += 1
        out[str(task)] = {"frames": n, "mean_abs_err_arm": float(np.mean(arm)),
                          "zero_action_err_arm": float(np.mean(zero)), "gripper_sign_agree": gripper_ok / n}
        print(task, out[str(task)], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
