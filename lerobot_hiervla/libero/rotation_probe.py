"""How continuous is the axis-angle part of LIBERO's state? Measured on expert roll-outs and wrist rotations.

    python -m lerobot_hiervla.libero.rotation_probe --suites libero_spatial libero_object \
        --task-ids 0 1 2 3 4 5 6 7 8 9 --attempts 2 --out docs/state_rotation_probe.json

LIBERO's 8-d state holds the EEF orientation as an axis-angle vector (`LiberoProcessorStep`:
quaternion -> axis * angle). A top-down gripper sits near angle pi, where the same orientation has
two axis-angle vectors (axis * pi and -axis * pi): whether neighbouring frames jump between them depends
on the quaternion's sign from frame to frame. For each step this reports the change of the axis-angle
vector next to the true rotation between the frames (geodesic angle) and the change of the 6-D
rotation features HierVLA uses (`state_features.py`); a "jump" is an axis-angle step more than 0.5 rad
larger than the true rotation. Camera-free simulators (rendering never changes the physics).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def step_stats(states: np.ndarray) -> dict:
    """Per-step changes of an episode's orientation: (T, 8) raw states -> summary dict."""
    from lerobot_hiervla.state_features import axis_angle_to_matrix, matrix_to_rot6d

    aa = torch.from_numpy(states[:, 3:6]).double()
    rot = axis_angle_to_matrix(aa)  # (T, 3, 3)
    rel = rot[:-1].transpose(-1, -2) @ rot[1:]  # (T-1, 3, 3) rotation between neighbouring frames
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    geodesic = torch.arccos(cos)  # (T-1,) true rotation per step, rad
    aa_step = (aa[1:] - aa[:-1]).norm(dim=-1)  # (T-1,)
    r6 = matrix_to_rot6d(rot)
    r6_step = (r6[1:] - r6[:-1]).norm(dim=-1)
    angle = aa.norm(dim=-1)
    return dict(
        steps=int(len(states)), angle_min=float(angle.min()), angle_max=float(angle.max()),
        max_axis_angle_step=float(aa_step.max()), max_true_rotation_step=float(geodesic.max()),
        max_rot6d_step=float(r6_step.max()), jumps=int(((aa_step - geodesic) > 0.5).sum()),
    )


def expert_episodes(suite: str, task_ids, attempts: int, offset: int) -> list[dict]:
    from lerobot_hiervla.libero.demos_cli import episode_seed
    from lerobot_hiervla.libero.recorder import TaskEnv, rollout

    out = []
    for t in task_ids:
        tenv = TaskEnv(suite, t, cameras=False)
        for i in range(offset, offset + attempts):
            ep = rollout(tenv, i, seed=episode_seed(0, suite, t, i, 0))
            out.append(dict(suite=suite, task_id=t, init_state_index=i, success=ep.success, **step_stats(ep.states)))
            print(json.dumps(out[-1]), flush=True)
        tenv.close()
    return out


def wrist_rotations(suite: str, task_id: int, steps: int) -> list[dict]:
    """Turn the wrist at full speed about each axis, both ways, from init state 0."""
    from lerobot_hiervla.libero.recorder import TaskEnv, state_from_obs

    tenv = TaskEnv(suite, task_id, cameras=False)
    out = []
    for axis, name in ((3, "roll"), (4, "pitch"), (5, "yaw")):
        for sign in (1.0, -1.0):
            obs = tenv.reset(0, seed=0)
            states = [state_from_obs(obs)]
            action = np.array([0, 0, 0, 0, 0, 0, -1.0], np.float32)
            action[axis] = sign
            for _ in range(steps):
                obs, _, _, _ = tenv.env.step(action)
                states.append(state_from_obs(obs))
            out.append(dict(suite=suite, task_id=task_id, motion=f"{name} {'+' if sign > 0 else '-'}",
                            **step_stats(np.stack(states))))
            print(json.dumps(out[-1]), flush=True)
    tenv.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suites", nargs="+", default=["libero_spatial", "libero_object"])
    p.add_argument("--task-ids", type=int, nargs="+", default=list(range(10)))
    p.add_argument("--attempts", type=int, default=2)
    p.add_argument("--init-state-offset", type=int, default=10)
    p.add_argument("--rotation-steps", type=int, default=120, help="steps of each full-speed wrist turn")
    p.add_argument("--out", type=Path, default=Path("docs/state_rotation_probe.json"))
    a = p.parse_args(argv)
    t0 = time.time()
    expert, turns = [], []
    for suite in a.suites:
        expert += expert_episodes(suite, a.task_ids, a.attempts, a.init_state_offset)
        turns += wrist_rotations(suite, a.task_ids[0], a.rotation_steps)
    summary = dict(
        expert_episodes=len(expert),
        expert_angle_range=[min(e["angle_min"] for e in expert), max(e["angle_max"] for e in expert)],
        expert_max_axis_angle_step=max(e["max_axis_angle_step"] for e in expert),
        expert_max_true_rotation_step=max(e["max_true_rotation_step"] for e in expert),
        expert_jumps=sum(e["jumps"] for e in expert),
        expert_episodes_with_jumps=sum(1 for e in expert if e["jumps"]),
        wrist_turn_jumps=sum(r["jumps"] for r in turns),
        wrist_turn_max_axis_angle_step=max(r["max_axis_angle_step"] for r in turns),
        wrist_turn_max_true_rotation_step=max(r["max_true_rotation_step"] for r in turns),
        wrist_turn_max_rot6d_step=max(r["max_rot6d_step"] for r in turns),
        wall_s=round(time.time() - t0, 1),
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(dict(summary=summary, expert=expert, wrist_turns=turns), indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
