"""Stage 2 plumbing: load the stage-1 checkpoint, and cache the frozen high level's z per dataset frame.

With the high level frozen, z(frame) is a fixed function of the frame's images, instruction and state.
Stage 2 trains the low level at frame t from the skill of its horizon start t0 = t - k; computing z(t0)
on the fly would decode t0's video frames and run the VLM on every batch. Instead one pass over the
dataset computes z for every frame, stores it (safetensors, ~0.5 KB per frame at d = 128) under a key that
hashes everything z depends on — the stage-1 weights, the dataset's files, the image and tokenizer
settings — and every later epoch and run reads it back. Change any of those and the key changes.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import time
from pathlib import Path

import torch
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from lerobot_hiervla.atomic_io import atomic_write, atomic_write_text


# Fields of HierVLAConfig that change the high level's output, hence must match the stage-1 checkpoint.
HIGH_LEVEL_FIELDS = (
    "vlm_model_name", "num_vlm_layers", "vlm_image_size", "skill_dim", "skill_encoder_dim",
    "skill_encoder_heads", "side_camera_key", "wrist_camera_key", "tokenizer_max_length", "state_rotation",
)
# Fields that fix the waypoint decoder's shape and meaning.
DECODER_FIELDS = ("skill_horizon", "waypoint_query_times", "eef_history_length", "waypoint_hidden_dim",
                  "waypoint_layers", "eef_pose_dims")
# The state features (fitted on stage 1's data) travel with the high level: z and the decoder depend on them.
SKILL_PREFIXES = ("high_level.", "waypoint_decoder.", "state_features.")


def stop_decoding_side_camera(dataset_meta, side_camera_key: str) -> bool:
    """Stage 2 reads z from the skill cache, so the training batches never use the side camera: drop its
    video from this run's dataset features (the dataset decodes exactly the video keys of its metadata),
    which saves one video decode per sample. The policy's own input features keep the camera (inference
    runs the VLM on it), and the skill cache reads its frames through a dataset of its own.

    Only video features are dropped; an image-stored camera is a parquet column the dataset loads anyway.
    Returns whether the camera was dropped.
    """
    features = getattr(getattr(dataset_meta, "info", None), "features", None)
    if not isinstance(features, dict) or features.get(side_camera_key, {}).get("dtype") != "video":
        return False
    del features[side_camera_key]
    logging.info("HierVLA stage 2: z comes from the skill cache, so the side camera %r is not decoded for "
                 "training batches", side_camera_key)
    return True


def resolve_checkpoint(path_or_repo: str) -> Path:
    """A local `pretrained_model` folder, or a hub id downloaded to the local cache."""
    from .paths import local_path_or_hub_id

    found = local_path_or_hub_id(path_or_repo, "skill_checkpoint")
    if isinstance(found, Path):
        if not found.is_dir():
            raise FileNotFoundError(f"skill_checkpoint={path_or_repo!r} is a file; pass its pretrained_model folder.")
        return found
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(found, allow_patterns=["*.json", "*.safetensors"]))


def load_skill_checkpoint(policy, path_or_repo: str) -> None:
    """Copy the stage-1 high level + waypoint decoder into `policy`, after checking they fit it."""
    from lerobot.configs import PreTrainedConfig
    from safetensors.torch import load_file

    folder = resolve_checkpoint(path_or_repo)
    for name in ("config.json", "model.safetensors"):
        if not (folder / name).is_file():
            raise FileNotFoundError(
                f"skill_checkpoint {folder} has no {name}: point it at a stage-1 run's "
                "checkpoints/<step>/pretrained_model folder."
            )
    stage1 = PreTrainedConfig.from_pretrained(folder)
    if stage1.type != "hiervla":
        raise ValueError(f"skill_checkpoint {folder} is a {stage1.type!r} policy, not hiervla.")
    cfg = policy.config
    mismatched = {
        f: (getattr(stage1, f), getattr(cfg, f))
        for f in HIGH_LEVEL_FIELDS + DECODER_FIELDS
        if getattr(stage1, f) != getattr(cfg, f)
    }
    if stage1.robot_state_feature.shape != cfg.robot_state_feature.shape:
        mismatched["observation.state shape"] = (stage1.robot_state_feature.shape, cfg.robot_state_feature.shape)
    if mismatched:
        detail = "; ".join(f"{k}: checkpoint {a!r} vs this run {b!r}" for k, (a, b) in mismatched.items())
        raise ValueError(
            f"skill_checkpoint {folder} does not match this configuration ({detail}). Pass the same values "
            "as in stage 1 (e.g. --policy.<field>=<checkpoint value>)."
        )
    state = load_file(str(folder / "model.safetensors"))
    for prefix in SKILL_PREFIXES:
        module = getattr(policy, prefix.rstrip("."))
        sub = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        module.load_state_dict(sub, strict=True)  # raises on any missing / unexpected / mis-shaped key


def _file_digest(path: Path, h) -> None:
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def cache_key(policy, dataset_root: Path) -> str:
    """sha256 over the high level's weights and state features (as loaded, so a fresh stage-2 run and its
    `--resume=true` get the same key), the dataset's files, the high level's input settings and the dtype the
    VLM runs in."""
    cfg = policy.config
    h = hashlib.sha256()
    settings = {f: getattr(cfg, f) for f in HIGH_LEVEL_FIELDS}
    settings["effective_image_size"] = policy.high_level.image_size
    # A bf16-built table is not the fp32 one: a run in the other dtype builds its own instead of training on it.
    settings["inference_dtype"] = cfg.inference_dtype
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    tensors = {f"high_level.{k}": v for k, v in policy.high_level.state_dict().items()}
    tensors.update({f"state_features.{k}": v for k, v in policy.state_features.state_dict().items()})
    for k, v in sorted(tensors.items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())  # any dtype
    for meta in sorted(Path(dataset_root).glob("meta/**/*")):
        if meta.is_file() and meta.suffix in (".json", ".jsonl", ".parquet"):
            _file_digest(meta, h)
    for f in sorted(Path(dataset_root).glob("data/**/*.parquet")) + sorted(Path(dataset_root).glob("videos/**/*")):
        if f.is_file():  # name + size: hashing every video byte would cost as much as decoding it
            h.update(f"{f.relative_to(dataset_root)}:{f.stat().st_size}".encode())
    return h.hexdigest()[:32]


def default_cache_dir() -> Path:
    return Path(os.environ.get("HIERVLA_CACHE", Path.home() / ".cache" / "lerobot_hiervla")) / "skill_cache"


class SkillCache:
    """z of every frame of the state table, row r = the table's row r. (N, d) float32, `index` (N,)."""

    def __init__(self, z: Tensor, index: Tensor, path: Path | None = None):
        self.z = z
        self.index = index
        self.path = path

    def lookup(self, index: Tensor, table) -> Tensor:
        """z of the given global frame indices (B,) -> (B, d), rows resolved through the state table."""
        return self.z[table.rows(index)]

    @classmethod
    def build_or_load(cls, policy, dataset_meta, dataset_stats, num_workers: int | None = None) -> "SkillCache":
        from safetensors.torch import load_file

        if dataset_meta is None:
            raise RuntimeError("the stage-2 skill cache needs dataset_meta (lerobot-train passes it).")
        root = Path(dataset_meta.root)
        key = cache_key(policy, root)
        cache_dir = Path(policy.config.skill_cache_dir) if policy.config.skill_cache_dir else default_cache_dir()
        path = cache_dir / f"{key}.safetensors"
        table = policy.state_table()
        cached = cls._load(path, table)
        if cached is not None:
            logging.info("HierVLA skill cache: reusing %s (%d frames)", path, len(table))
            return cached
        rank, world = _rank_and_world()
        path.parent.mkdir(parents=True, exist_ok=True)
        # Every process computes its shard (frames rank, rank + world, ...) and writes it atomically; after
        # a barrier the first process joins the shards into the cache file, atomically again, so nobody ever
        # reads a half-written cache and a crash leaves only shard files that no later run trusts.
        shard_path = path.with_name(f"{path.stem}.shard{rank}of{world}.safetensors")
        build_start = time.time()
        rows, z = compute_all_skills(policy, dataset_meta, dataset_stats, table, rank, world, num_workers)
        _atomic_save({"rows": rows, "z": z}, shard_path, key)
        _barrier(world)
        if rank == 0:
            z_all = torch.full((len(table), policy.config.skill_dim), float("nan"))
            for r in range(world):
                shard = path.with_name(f"{path.stem}.shard{r}of{world}.safetensors")
                part = load_file(str(shard))
                z_all[part["rows"]] = part["z"]
                shard.unlink()
            if torch.isnan(z_all).any():
                raise RuntimeError("skill cache: some dataset frames were not visited; is the dataset complete?")
            _atomic_save({"z": z_all, "index": table.index.clone()}, path, key)
            record = {"frames": len(table), "processes": world, "build_s": round(time.time() - build_start, 1),
                      "finished_unix": round(time.time(), 1)}
            atomic_write_text(build_record_path(path), json.dumps(record, indent=1))
            logging.info("HierVLA skill cache written: %s (%d frames, %d process(es), %.0f s)", path, len(table),
                         world, record["build_s"])
        _barrier(world)
        loaded = cls._load(path, table)
        if loaded is None:
            raise RuntimeError(f"skill cache {path} was not written; see the first process's log.")
        return loaded

    @classmethod
    def _load(cls, path: Path, table) -> "SkillCache | None":
        from safetensors.torch import load_file

        if not path.is_file():
            return None
        data = load_file(str(path))
        if "index" in data and torch.equal(data["index"], table.index):
            return cls(data["z"], data["index"], path)
        logging.warning("skill cache %s covers other frames than this run's dataset: rebuilding", path)
        return None


def _rank_and_world() -> tuple[int, int]:
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


def build_record_path(cache_path: Path) -> Path:
    """The JSON beside a cache file that records its build: {"frames", "processes", "build_s" (the first process's
    wall seconds from opening the dataset to writing the file), "finished_unix"}. Tools that budget
    a training run (hiervla-study) read the build's cost from it rather than from the log."""
    return cache_path.with_name(f"{cache_path.stem}.build.json")


def _atomic_save(tensors: dict, path: Path, key: str) -> None:
    from safetensors.torch import save_file

    atomic_write(path, lambda tmp: save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp),
                                             metadata={"key": key}))


# Consecutive frames read together for the cache: one video seek and one sequential decode serve them all,
# where reading frame by frame pays a file open, a seek and a decode from the keyframe per frame and camera.
FRAMES_PER_READ = 16


def _runs(dataset, table, group: int) -> tuple[list[int], list[int]]:
    """(first rows, lengths) of runs of at most `group` frames that cover every frame exactly once, each
    episode cut into runs from its first frame; rows are relative to the episode-filtered dataset."""
    index = torch.from_numpy(dataset.hf_dataset.data.column("index").to_numpy())  # (N,) global frame index
    starts = torch.nonzero(table.steps_into_episode(index) % group == 0).flatten()  # (R,)
    first = index[starts]
    lengths = torch.clamp(table.episode_last[table.rows(first)] - first + 1, max=group)  # (R,)
    return starts.tolist(), lengths.tolist()


def _unroll_runs(items: list[dict], keys: tuple[str, ...]) -> dict:
    """Collate runs into one batch of frames: each item holds `keys` as (G, ...) runs, padded past its
    episode's end (`<key>_is_pad`); the padded frames are dropped. -> {key: (M, ...), "task", "index" (M,)}"""
    frames = []
    for item in items:
        keep = ~item[f"{keys[0]}_is_pad"]  # (G,)
        for j in torch.nonzero(keep).flatten().tolist():
            frames.append({**{k: item[k][j] for k in keys}, "task": item["task"], "index": item["index"] + j})
    return torch.utils.data.default_collate(frames)


@torch.no_grad()
def compute_all_skills(policy, dataset_meta, dataset_stats, table, rank: int = 0, world: int = 1,
                       num_workers: int | None = None) -> tuple[Tensor, Tensor]:
    """One pass of the frozen high level over the frames of the state table (this process's shard: every
    `world`-th run of FRAMES_PER_READ frames from run `rank`), through the policy's own preprocessor and the
    VLM's inference dtype. Returns (rows (M,) of the table, z (M, d))."""
    import math

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from .processor_hiervla import make_hiervla_pre_post_processors

    cfg = policy.config
    keys = (cfg.side_camera_key, cfg.wrist_camera_key, OBS_STATE)
    run = [j / dataset_meta.fps for j in range(FRAMES_PER_READ)]  # (G,) offsets of one run, in seconds
    dataset = LeRobotDataset(dataset_meta.repo_id, root=dataset_meta.root, episodes=table.episodes,
                             delta_timestamps={k: run for k in keys})
    starts, lengths = _runs(dataset, table, FRAMES_PER_READ)
    shard = torch.utils.data.Subset(dataset, starts[rank::world])
    total = sum(lengths[rank::world])  # frames of this shard
    preprocessor, _ = make_hiervla_pre_post_processors(cfg, dataset_stats)
    # Loader processes pay off only with cores to spare beside the forward pass: on 2 cores they compete with
    # it, and reading in the main process (the dataset decodes the two cameras in threads) was faster.
    workers = (0 if (os.cpu_count() or 1) <= 2 else 2) if num_workers is None else num_workers
    runs_per_batch = max(1, math.ceil(cfg.skill_cache_batch_size / FRAMES_PER_READ))
    loader = torch.utils.data.DataLoader(shard, batch_size=runs_per_batch, shuffle=False, num_workers=workers,
                                         collate_fn=functools.partial(_unroll_runs, keys=keys))
    rows, zs = [], []
    was_training = policy.high_level.training
    policy.high_level.eval()
    logging.info("HierVLA skill cache: computing z for %d of %d frames (%d runs of <= %d; process %d of %d, %s)",
                 total, len(table), len(shard), FRAMES_PER_READ, rank + 1, world, cfg.inference_dtype)
    start, done, last_log = time.perf_counter(), 0, time.perf_counter()
    for raw in loader:
        for lo in range(0, len(raw["index"]), cfg.skill_cache_batch_size):  # (B, ...) VLM batches of a read
            part = {k: v[lo : lo + cfg.skill_cache_batch_size] for k, v in raw.items()}
            batch = preprocessor(part)
            with policy._vlm_context():
                z = policy._skill(batch)
            rows.append(table.rows(batch["index"]))
            zs.append(z.float().cpu())
            done += len(z)
        if time.perf_counter() - last_log > 30 or done == total:
            rate = done / max(time.perf_counter() - start, 1e-9)
            logging.info("HierVLA skill cache: %d/%d frames, %.1f frames/s", done, total, rate)
            last_log = time.perf_counter()
    policy.high_level.train(was_training)
    if not zs:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, cfg.skill_dim)
    return torch.cat(rows), torch.cat(zs)
