#!/usr/bin/env bash
# Two-stage HierVLA training on a LeRobot LIBERO dataset, then LIBERO evaluation — LeRobot's own CLIs.
# Defaults: the public HuggingFaceVLA/libero data and SmolVLM2-500M (needs hub access and, realistically,
# a GPU). Offline, point DATASET/ROOT at a set made by `hiervla-demos` and VLM at a local VLM folder.
set -euo pipefail
DATASET=${DATASET:-HuggingFaceVLA/libero}
ROOT=${ROOT:-}                       # e.g. outputs/demos_spatial for a local dataset
VLM=${VLM:-HuggingFaceTB/SmolVLM2-500M-Video-Instruct}
DEVICE=${DEVICE:-cuda}
OUT=${OUT:-outputs/hiervla}
root_flag=()
[ -n "$ROOT" ] && root_flag=(--dataset.root="$ROOT")

lerobot-train --config_path=configs/hiervla_libero_skill.json --dataset.repo_id="$DATASET" "${root_flag[@]}" \
  --policy.vlm_model_name="$VLM" --policy.device="$DEVICE" --output_dir="$OUT/skill" "$@"
lerobot-train --config_path=configs/hiervla_libero_control.json --dataset.repo_id="$DATASET" "${root_flag[@]}" \
  --policy.vlm_model_name="$VLM" --policy.device="$DEVICE" --output_dir="$OUT/control" \
  --policy.skill_checkpoint="$OUT/skill/checkpoints/last/pretrained_model" "$@"
eval_flags=(--eval.n_episodes="${EVAL_EPISODES:-50}")
[ -n "${EPISODE_LENGTH:-}" ] && eval_flags+=(--env.episode_length="$EPISODE_LENGTH")
[ -n "${TASK_IDS:-}" ] && eval_flags+=(--env.task_ids="$TASK_IDS")
lerobot-eval --config_path=configs/hiervla_libero_eval.json --policy.device="$DEVICE" "${eval_flags[@]}" \
  --policy.path="$OUT/control/checkpoints/last/pretrained_model" --output_dir="$OUT/eval"
