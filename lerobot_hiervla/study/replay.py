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
`overrides` (`--policy.KEY=VALUE`) change the saved config before the policy is built, so the replay runs the
policy as the study evaluates it (Diffusion Policy with DDIM and 10 denoising steps: DDPM's 100 cost ~29 s per
chunk on a 2-core CPU).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

ARM_DIMS = 6
GRIPPER_DIM = 6


def _literal(value: str):
    """A number, bool or null written as JSON, else the text itself (for a field whose current value is None)."""
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def apply_overrides(cfg, overrides: list[str]) -> dict:
    """Set `--policy.KEY=VALUE` flags on a policy config, each VALUE cast to the type of the field's current
    value (read as JSON when that is None); returns {KEY: new value}. An unknown KEY or a flag of another form
    is an error naming it."""
    applied = {}
    for flag in overrides:
        key, sep, value = flag.removeprefix("--policy.").partition("=")
        if not flag.startswith("--policy.") or not sep:
            raise ValueError(f"replay override {flag!r}: expected --policy.KEY=VALUE")
        if not hasattr(cfg, key):
            raise ValueError(f"replay override {flag!r}: {type(cfg).__name__} has no field {key!r}")
        old = getattr(cfg, key)
        if isinstance(old, bool):
            if value.lower() not in ("true", "false"):
                raise ValueError(f"replay override {flag!r}: {key} is a bool (true or false)")
            new = value.lower() == "true"
        else:
            new = _literal(value) if old is None else type(old)(value)
        setattr(cfg, key, new)
        applied[key] = new
    return applied


def replay_actions(policy_path: str | Path, repo_id: str, root: str | Path | None, *, episodes_per_task: int = 2,
                   frames: int = 100, allowed_episodes: set[int] | None = None, overrides: list[str] = (),
                   say=None) -> dict:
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
    applied = apply_overrides(cfg, list(overrides))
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
            "beats_zero_motion": arm_err < zero_err, "overrides": applied, "per_task": per_task}
