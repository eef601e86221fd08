"""Future (and past) robot states by dataset index, without decoding any extra video frame.

The SNN weights, the waypoint targets and the recent EEF history need `observation.state` at t + k of the
same episode. LeRobot's `observation_delta_indices` would fetch every `observation.*` key at every offset,
cameras included: a 20-step future would decode 40 extra video frames per sample. The state column is
tabular and small (LIBERO: ~270k frames x 8 floats = 8.6 MB), so we read it once into a table keyed by the
global `index` column, and gather by `batch["index"]` (which LeRobot's preprocessor keeps).

Episode bounds and data files come from LeRobot's dataset metadata (`meta.episodes`:
`dataset_from_index`, `dataset_to_index`, `get_data_file_path`), so a training run on a subset of
episodes (`--dataset.episodes=[...]`, which downloads only their files) works: the table holds the
episodes whose data is on disk, and a batch index outside them is an error that names the episode.
Offsets are clamped to the sample's own episode, as LeRobot clamps `delta_timestamps`: past the end of
an episode the robot rests at its final state.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import Tensor


class StateTable:
    """`observation.state` of the episodes on disk, gatherable by global frame index and offset.

    Attributes (tensors, never saved in checkpoints):
        states: (N, S) float32 raw states of the loaded frames, episode by episode.
        row_of_index: (max_index + 1,) int64 row of each global frame index, -1 where not loaded.
        episode_of_index: (max_index + 1,) int64 episode of each global index, loaded or not.
        episode_first, episode_last: (N,) int64 first / last *global index* of each row's episode.
        episodes: sorted episode indices held.
    """

    def __init__(self, index: np.ndarray, episode_index: np.ndarray, states: np.ndarray,
                 bounds: dict[int, tuple[int, int]], total_index: int | None = None):
        if len(index) == 0:
            raise ValueError("the dataset has no frames on disk")
        order = np.lexsort((index, episode_index))
        index, episode_index = index[order].astype(np.int64), episode_index[order].astype(np.int64)
        self.states = torch.from_numpy(np.ascontiguousarray(states[order], dtype=np.float32))
        self.episodes = sorted(int(e) for e in np.unique(episode_index))
        size = max(int(index.max()) + 1, total_index or 0)
        row_of = np.full(size, -1, np.int64)
        row_of[index] = np.arange(len(index))
        ep_of = np.full(size, -1, np.int64)
        for ep, (lo, hi) in bounds.items():  # every episode of the dataset, held or not (error messages)
            ep_of[lo : hi + 1] = ep
        first = np.empty(len(index), np.int64)
        last = np.empty(len(index), np.int64)
        for ep in self.episodes:
            lo, hi = bounds[ep]  # global index range [lo, hi] of the episode, from the metadata
            rows = np.flatnonzero(episode_index == ep)
            if len(rows) != hi - lo + 1 or not np.array_equal(index[rows], np.arange(lo, hi + 1)):
                raise ValueError(
                    f"episode {ep}: its data file holds {len(rows)} frames with index "
                    f"{index[rows].min() if len(rows) else None}..{index[rows].max() if len(rows) else None}, "
                    f"but the dataset metadata says {lo}..{hi}; the dataset's files disagree with meta/episodes."
                )
            first[rows], last[rows] = lo, hi
        self.row_of_index = torch.from_numpy(row_of)
        self.episode_of_index = torch.from_numpy(ep_of)
        self.episode_first = torch.from_numpy(first)
        self.episode_last = torch.from_numpy(last)
        self.index = torch.from_numpy(index)  # (N,) global index of each row

    def __len__(self) -> int:
        return self.states.shape[0]

    @classmethod
    def from_metadata(cls, meta, state_key: str = "observation.state") -> "StateTable":
        """Read the state column of every episode whose data file is on disk, via LeRobot's metadata."""
        import pyarrow.parquet as pq

        from lerobot.datasets.io_utils import load_episodes

        episodes = meta.episodes if meta.episodes is not None else load_episodes(meta.root)
        ep_ids = [int(e) for e in episodes["episode_index"]]
        bounds = {e: (int(a), int(b) - 1) for e, a, b in
                  zip(ep_ids, episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True)}
        by_file: dict = {}
        for e in ep_ids:
            path = meta.root / meta.get_data_file_path(e)
            if path.is_file():
                by_file.setdefault(path, []).append(e)
        if not by_file:
            raise FileNotFoundError(
                f"no data files of {meta.repo_id!r} under {meta.root}: HierVLA reads future states from the "
                "dataset's own parquet files; download the episodes you train on (LeRobotDataset does this)."
            )
        idx, ep, st = [], [], []
        for path, wanted in sorted(by_file.items()):
            t = pq.read_table(path, columns=["index", "episode_index", state_key])
            e = t.column("episode_index").to_numpy()
            keep = np.isin(e, wanted)
            idx.append(t.column("index").to_numpy()[keep])
            ep.append(e[keep])
            st.append(np.stack(t.column(state_key).to_numpy(zero_copy_only=False))[keep])
        held = sum(len(v) for v in by_file.values())
        if held < len(ep_ids):
            logging.info("HierVLA state table: %d of %d episodes have their data on disk", held, len(ep_ids))
        return cls(np.concatenate(idx), np.concatenate(ep), np.concatenate(st).astype(np.float32), bounds,
                   total_index=meta.total_frames)

    def rows(self, index: Tensor) -> Tensor:
        """Rows of the given global frame indices, checking they are held. (B,) -> (B,)"""
        index = index.long().cpu()
        if index.min() < 0 or index.max() >= len(self.row_of_index):
            raise IndexError(
                f"batch['index'] has values in [{int(index.min())}, {int(index.max())}] but the dataset's frames "
                f"are 0..{len(self.row_of_index) - 1}: the policy was built with another dataset's metadata."
            )
        rows = self.row_of_index[index]
        if (rows < 0).any():
            bad = int(index[rows < 0][0])
            raise IndexError(
                f"frame index {bad} (episode {int(self.episode_of_index[bad])}) has no state in HierVLA's table: "
                f"its data file was not on disk when training started (held: episodes {self.episodes[:10]}...)."
            )
        return rows

    def gather(self, index: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
        """States at `index + offset`, clamped to each sample's episode.

        Args:
            index: (B,) global frame indices.
            offsets: (B, K) or (K,) integer offsets (may be negative).
        Returns:
            states (B, K, S) raw float32 on CPU, and in_episode (B, K) bool: False where clamped.
        """
        rows = self.rows(index)  # (B,)
        offsets = offsets.long().cpu()
        if offsets.ndim == 1:
            offsets = offsets[None].expand(rows.shape[0], -1)
        target = index.long().cpu()[:, None] + offsets  # (B, K) global indices
        lo = self.episode_first[rows][:, None]
        hi = self.episode_last[rows][:, None]
        in_episode = (target >= lo) & (target <= hi)
        clamped = torch.maximum(torch.minimum(target, hi), lo)
        return self.states[self.row_of_index[clamped]], in_episode

    def displacement_rms(self, features, horizon: int, floor: float) -> Tensor:
        """RMS over every frame of `features(state[t + horizon]) - features(state[t])` (clamped to the
        episode), per feature, at least `floor`. `features`: (N, S) -> (N, F). Returns (F,)."""
        feats = features(self.states)  # (N, F)
        target = torch.minimum(self.index + horizon, self.episode_last)
        disp = feats[self.row_of_index[target]] - feats
        return disp.pow(2).mean(0).sqrt().clamp_min(floor).to(feats.device)

    def steps_into_episode(self, index: Tensor) -> Tensor:
        """(B,) frames since the start of each sample's episode."""
        rows = self.rows(index)
        return index.long().cpu() - self.episode_first[rows]
