"""Shared builders for the tests: a tiny VLM, tiny configs, policies through LeRobot's own factory."""

from __future__ import annotations

import torch

from lerobot_hiervla.configuration_hiervla import HierVLAConfig

TINY = dict(
    load_vlm_weights=True, num_vlm_layers=2, skill_dim=16, skill_encoder_dim=32, skill_encoder_heads=4,
    waypoint_hidden_dim=32, waypoint_layers=2, low_level_dim=32, low_level_layers=1, low_level_heads=2,
    wrist_image_size=32, tokenizer_max_length=16, skill_horizon=4, chunk_size=4, eef_history_length=3,
    scheduler_warmup_steps=1, device="cpu",
)


def tiny_config(vlm_dir, **overrides) -> HierVLAConfig:
    return HierVLAConfig(vlm_model_name=str(vlm_dir), **{**TINY, **overrides})


def make_tiny_policy(cfg: HierVLAConfig, dataset):
    """The policy exactly as lerobot-train builds it (features, stats and metadata from the dataset)."""
    from lerobot.policies.factory import make_policy

    return make_policy(cfg, ds_meta=dataset.meta)


def preprocess(cfg, dataset, batch):
    from lerobot_hiervla.processor_hiervla import make_hiervla_pre_post_processors

    pre, _ = make_hiervla_pre_post_processors(cfg, dataset.meta.stats)
    return pre(batch)


def train_batch(cfg, dataset, indices):
    """A preprocessed training batch of the given frames, action chunks included."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = resolve_delta_timestamps(cfg, dataset.meta)
    ds = LeRobotDataset(dataset.repo_id, root=dataset.root, delta_timestamps=delta)
    items = [ds[i] for i in indices]
    batch = torch.utils.data.default_collate(items)
    return preprocess(cfg, dataset, batch)
