"""`hiervla-skill-cache`: build stage 2's skill cache ahead of training, in its own command.

    hiervla-skill-cache --policy.skill_checkpoint=<stage-1 pretrained_model> --dataset.repo_id=<id> \
        [--dataset.root=DIR] [--policy.skill_cache_dir=DIR] \
        [--policy.inference_dtype=bfloat16] [--policy.device=cuda] [--batch_size=16] [--num_workers=4]
    torchrun --nproc_per_node=N $(which hiervla-skill-cache) ...   # N processes, each builds a shard

The cache is one pass of the frozen stage-1 high level over every frame: hours for a large dataset, so run
it once here (sharded across processes or GPUs) and stage 2 (`lerobot-train --policy.stage=control` with
the same checkpoint, dataset and `skill_cache_dir`) finds it and logs that it reuses it. The file name is a
hash of the high level's weights, its input settings and the dataset's files; it is written atomically.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path


def build_cache(skill_checkpoint: str, repo_id: str, root: str | None = None, cache_dir: str | None = None,
                inference_dtype: str | None = None, device: str = "cpu", batch_size: int | None = None,
                num_workers: int | None = None) -> dict:
    """Build (or find) the skill cache; returns {"path", "frames", "reused"}, and for a build also
    {"build_s", "processes", "frames_per_s"} from the cache's own `<key>.build.json` record."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from .modeling_hiervla import HierVLAPolicy
    from .skill_cache import SkillCache, build_record_path, cache_key, default_cache_dir, resolve_checkpoint

    folder = resolve_checkpoint(skill_checkpoint)
    cfg = PreTrainedConfig.from_pretrained(folder)
    if cfg.type != "hiervla":
        raise ValueError(f"--policy.skill_checkpoint={skill_checkpoint!r} is a {cfg.type!r} policy, not hiervla.")
    cfg.stage, cfg.skill_checkpoint, cfg.device = "control", str(folder), device
    cfg.skill_cache_dir = cache_dir or cfg.skill_cache_dir
    if inference_dtype:
        cfg.inference_dtype = inference_dtype
    if batch_size:
        cfg.skill_cache_batch_size = batch_size
    meta = LeRobotDatasetMetadata(repo_id, root=root)  # every episode whose data is on disk is cached
    policy = HierVLAPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta).to(device)
    key = cache_key(policy, Path(meta.root))
    path = Path(cfg.skill_cache_dir or default_cache_dir()) / f"{key}.safetensors"
    reused = path.is_file()
    cache = SkillCache.build_or_load(policy, meta, meta.stats, num_workers=num_workers)
    frames = int(cache.z.shape[0])
    info = {"path": str(cache.path), "frames": frames, "reused": reused}
    if not reused:
        # The cache times its own build (the study's planner reads the same record): one clock, not two.
        record = json.loads(build_record_path(cache.path).read_text())
        info.update(build_s=record["build_s"], processes=record["processes"],
                    frames_per_s=round(frames / max(record["build_s"], 0.1), 2))
    return info


def _init_distributed() -> None:
    import torch

    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo" if not torch.cuda.is_available() else "nccl")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hiervla-skill-cache", description=__doc__.splitlines()[0])
    p.add_argument("--policy.skill_checkpoint", dest="skill_checkpoint", required=True)
    p.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    p.add_argument("--dataset.root", dest="root", default=None)
    p.add_argument("--policy.skill_cache_dir", dest="cache_dir", default=None)
    p.add_argument("--policy.inference_dtype", dest="inference_dtype", choices=("float32", "bfloat16"), default=None)
    p.add_argument("--policy.device", dest="device", default="cpu")
    p.add_argument("--batch_size", type=int, default=None)
    p.add_argument("--num_workers", type=int, default=None)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(asctime)s %(message)s", force=True)
    try:
        _init_distributed()
        info = build_cache(a.skill_checkpoint, a.repo_id, a.root, a.cache_dir, a.inference_dtype,
                           a.device, a.batch_size, a.num_workers)
    except (FileNotFoundError, ValueError) as err:
        print(f"hiervla-skill-cache: error: {err}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main())
