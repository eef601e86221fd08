"""Teacher-forced replay: does a trained policy reproduce recorded episodes? No simulator.

The first `frames` frames of `episodes_per_task` recorded episodes per task go through `select_action` in
order, as `lerobot-eval` would feed them, but with the recorded observations (so action chunks run open
loop as they would in the simulator). The actions are compared with the recorded ones:
- `arm_err`: mean |predicted - recorded| over the 6 arm dimensions;
- `zero_motion_err`: the same error for a predictor that always outputs zero motion (the floor a policy that
  uses its inputs must beat);
- `gripper_sign_agree`: the share of frames where the gripper command has the recorded sign.
A model whose output ignores its inputs (collapsed to one action) does not beat zero motion, however low its
training loss; the learning-rate probe uses this to reject such rates. Works for any LeRobot policy type.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

ARM_DIMS = 6
GRIPPER_DIM = 6


def replay_actions(policy_path: str | Path, repo_id: str, root: str | Path | None, *, episodes_per_task: int = 2,
                   frames: int = 100, allowed_episodes: set[int] | None = None, say=None) -> dict:
    """Replay `episodes_per_task` episodes of each task (the first ones, among `allowed_episodes` when given)
    through the policy at `policy_path`; returns per-task and pooled errors (see the module docstring)."""
    import numpy as np
    import torch

    import lerobot_hiervla  # noqa: F401 - registers the hiervla policy type
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    if episodes_per_task < 1 or frames < 1:
        raise ValueError(f"replay: episodes_per_task={episodes_per_task} and frames={frames} must be >= 1")
    cfg = PreTrainedConfig.from_pretrained(policy_path)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(policy_path, config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(policy_path))
    ds = LeRobotDataset(repo_id, root=root)
    by_task: dict[int, list[dict]] = defaultdict(list)
    for i in range(len(ds.meta.episodes)):
        ep = ds.meta.episodes[i]
        if allowed_episodes is None or int(ep["episode_index"]) in allowed_episodes:
            by_task[int(ds.hf_dataset[int(ep["dataset_from_index"])]["task_index"])].append(ep)
    if not by_task:
        raise ValueError(f"replay: no episode of {root} is among the allowed ones {sorted(allowed_episodes or [])}")
    per_task, all_arm, all_zero, all_agree = {}, [], [], []
    for task, episodes in sorted(by_task.items()):
        arm, zero, agree = [], [], []
        for ep in episodes[:episodes_per_task]:
            policy.reset()
            start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            for idx in range(start, min(stop, start + frames)):
                item = ds[idx]
                obs = {k: v.unsqueeze(0) for k, v in item.items() if k.startswith("observation.")}  # (1, ...)
                obs["task"] = [item["task"]]
                with torch.inference_mode():
                    action = post(policy.select_action(pre(obs)))[0].numpy()  # (A,)
                recorded = item["action"].numpy()  # (A,)
                arm.append(float(np.abs(action[:ARM_DIMS] - recorded[:ARM_DIMS]).mean()))
                zero.append(float(np.abs(recorded[:ARM_DIMS]).mean()))
                agree.append(float(np.sign(action[GRIPPER_DIM]) == np.sign(recorded[GRIPPER_DIM])))
        per_task[str(task)] = {"frames": len(arm), "arm_err": float(np.mean(arm)),
                               "zero_motion_err": float(np.mean(zero)), "gripper_sign_agree": float(np.mean(agree))}
        all_arm += arm
        all_zero += zero
        all_agree += agree
        if say:
            say(f"[replay] task {task}: {per_task[str(task)]}")
    arm_err, zero_err = float(np.mean(all_arm)), float(np.mean(all_zero))
    return {"frames": len(all_arm), "episodes_per_task": episodes_per_task, "arm_err": round(arm_err, 5),
            "zero_motion_err": round(zero_err, 5), "gripper_sign_agree": round(float(np.mean(all_agree)), 4),
            "beats_zero_motion": arm_err < zero_err, "per_task": per_task}
