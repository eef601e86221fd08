"""The HierVLA section appended to LeRobot's model card when a checkpoint is pushed to the hub."""

from __future__ import annotations

CARD_SECTION = """
## HierVLA: a hierarchical VLA with continuous skill abstraction

A VLM-based high level (instruction + side view + wrist view, robot state) predicts one continuous skill
embedding `z` every `skill_horizon={skill_horizon}` control steps; a waypoint decoder turns `z`, the recent
end-effector trajectory and the low-level timestep into midpoint / endpoint subgoals (steps
{query_times} of the horizon); a flow-matching transformer low level turns wrist view, proprioception,
timestep and the relative waypoints into a chunk of {chunk_size} actions ({denoise} Euler steps) at every
control step. VLM: `{vlm}` (first {layers} LM layers). This checkpoint was trained in stage `{stage}`.

### Install
```bash
# from a checkout of the lerobot_hiervla repository (distribution: lerobot_policy_hiervla)
pip install '.[libero]'      # next to lerobot >=0.6.1,<0.7; plain `pip install .` without LIBERO
hiervla-libero-setup         # once, for LIBERO evaluation
```
LeRobot discovers the plugin by its distribution name; `--policy.type=hiervla` then works in every CLI.

### Train (two stages)
```bash
# stage 1: skill space (weighted Soft-Nearest-Neighbour over future trajectories + waypoint losses)
lerobot-train --policy.type=hiervla --policy.stage=skill \\
  --dataset.repo_id=HuggingFaceVLA/libero --output_dir=outputs/hiervla_skill
# stage 2: low level (flow matching) on the frozen high level
lerobot-train --policy.type=hiervla --policy.stage=control \\
  --policy.skill_checkpoint=outputs/hiervla_skill/checkpoints/last/pretrained_model \\
  --dataset.repo_id=HuggingFaceVLA/libero --output_dir=outputs/hiervla_control
```

### Evaluate on LIBERO
```bash
lerobot-eval --policy.path={repo_id} --env.type=libero --env.task=libero_spatial \\
  --env.observation_height={image_h} --env.observation_width={image_w} --eval.n_episodes=10 --eval.batch_size=1
```
Render the simulator at the size the policy was trained on ({image_h} x {image_w}); LeRobot's LIBERO env
renders 360 x 360 unless told.
The VLM runs once per skill horizon: a T-step episode makes ceil(T / {skill_horizon}) VLM calls.
"""


def hiervla_card_section(config) -> str:
    side = config.image_features.get(config.side_camera_key)
    image_h, image_w = (side.shape[1], side.shape[2]) if side is not None else (256, 256)
    return CARD_SECTION.format(
        image_h=image_h, image_w=image_w,
        skill_horizon=config.skill_horizon, query_times=config.waypoint_query_times, chunk_size=config.chunk_size,
        denoise=config.num_denoise_steps, vlm=config.vlm_model_name, layers=config.num_vlm_layers or "all",
        stage=config.stage, repo_id=config.repo_id or "<your-hub-id>",
    )
