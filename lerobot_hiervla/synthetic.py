"""Tiny LeRobot-format datasets made on the fly (tests, benchmarks): the LIBERO schema, synthetic motion.

Each episode moves the EEF smoothly toward its own goal and closes the gripper halfway, so future
trajectories differ between episodes and agree within one; images carry a colour code of the episode so
the VLM has something to see. For data from the real simulator use `hiervla-demos`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TASKS = ("put the black bowl on the plate", "pick up the alphabet soup and place it in the basket")
STATE_NAMES = ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper_1", "gripper_2"]
ACTION_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]


def libero_features(image_size: int, use_videos: bool) -> dict:
    img = {"dtype": "video" if use_videos else "image", "shape": (image_size, image_size, 3),
           "names": ["height", "width", "channel"]}
    return {
        "observation.images.image": dict(img),
        "observation.images.image2": dict(img),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }


def make_synthetic_libero_dataset(root: str | Path, repo_id: str = "local/hiervla_synthetic",
                                  episodes: int = 4, frames: int = 30, image_size: int = 64,
                                  use_videos: bool = False, seed: int = 0, data_files_size_in_mb: float | None = None):
    """Write and return a finalised `LeRobotDataset` (fps 20) at `root` (must not exist).

    A tiny `data_files_size_in_mb` (1e-6) writes every episode to its own parquet file (as a hub dataset whose
    episodes are downloaded one by one)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id, fps=20, features=libero_features(image_size, use_videos),
                               root=root, use_videos=use_videos, data_files_size_in_mb=data_files_size_in_mb)
    for ep in range(episodes):
        goal = rng.uniform(-0.2, 0.2, size=3).astype(np.float32)
        pos = np.array([0.0, 0.0, 1.0], np.float32)
        colour = rng.integers(0, 255, size=3)
        for t in range(frames):
            delta = np.clip((goal - pos) * 0.2, -0.05, 0.05).astype(np.float32)
            close = t >= frames // 2
            grip = np.full(2, 0.0 if close else 0.04, np.float32)
            state = np.concatenate([pos, [3.14, 0.0, 0.0], grip]).astype(np.float32)
            action = np.concatenate([delta / 0.05, [0.0, 0.0, 0.0], [1.0 if close else -1.0]]).astype(np.float32)
            side = np.full((image_size, image_size, 3), colour, np.uint8)
            side[: (t * image_size) // frames] = 255 - colour  # a bar that grows over the episode
            wrist = np.roll(side, t, axis=1)
            ds.add_frame({"observation.images.image": side, "observation.images.image2": wrist,
                          "observation.state": state, "action": np.clip(action, -1, 1),
                          "task": TASKS[ep % len(TASKS)]})
            pos = pos + delta
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(repo_id, root=root)
