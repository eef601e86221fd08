"""Future (and past) robot states by dataset index, without decoding any extra video frame.

The SNN weights, the waypoint targets and the recent EEF history need `observation.state` at t + k of the
same episode. LeRobot's `observation_delta_indices` would fetch every `observation.*` key at every offset,
cameras included: a 20-step future would decode 40 extra video frames per sample. The state column is
tabular and small (LIBERO: ~270k frames x 8 floats = 8.6 MB), so we read it once from the dataset's
parquet files into a table keyed by the global `index` column, and gather by `batch["index"]` (which
LeRobot's preprocessor keeps). Offsets are clamped to the sample's own episode, as LeRobot clamps
`delta_timestamps` (and we report which steps were clamped).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor


class StateTable:
    """`observation.state` of every frame, gatherable by global frame index and offset.

    Attributes (tensors, never saved in checkpoints):
        states: (N, S) float32 raw states, row r = frame with global index `first_index + r`.
        episode_start, episode_end: (N,) int64 first / last row of each row's episode.
    """

    def __init__(self, index: np.ndarray, episode_index: np.ndarray, states: np.ndarray):
        order = np.argsort(index, kind="stable")
        index, episode_index, states = index[order], episode_index[order], states[order]
        if len(index) == 0:
            raise ValueError("the dataset has no frames")
        self.first_index = int(index[0])
        if not np.array_equal(index, np.arange(self.first_index, self.first_index + len(index))):
            raise ValueError(
                "the dataset's `index` column is not contiguous; HierVLA's future-state lookup needs the "
                "global frame index LeRobot writes (0..N-1). Re-create the dataset with LeRobot's writer."
            )
        # Episodes are contiguous runs of rows (LeRobot writes frames episode by episode).
        change = np.flatnonzero(np.diff(episode_index)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(index)]]) - 1
        run_id = np.repeat(np.arange(len(starts)), ends - starts + 1)
        self.states = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32))
        self.episode_start = torch.from_numpy(starts[run_id].astype(np.int64))
        self.episode_end = torch.from_numpy(ends[run_id].astype(np.int64))

    def __len__(self) -> int:
        return self.states.shape[0]

    @classmethod
    def from_dataset_root(cls, root: str | Path, state_key: str = "observation.state") -> "StateTable":
        """Read `index`, `episode_index` and the state column from `root/data/**/*.parquet`."""
        import pyarrow.parquet as pq

        files = sorted(Path(root).glob("data/**/*.parquet"))
        if not files:
            raise FileNotFoundError(
                f"no parquet files under {Path(root) / 'data'}: HierVLA reads future states from the "
                "dataset's own data files; is the dataset fully downloaded?"
            )
        idx, ep, st = [], [], []
        for f in files:
            t = pq.read_table(f, columns=["index", "episode_index", state_key])
            idx.append(t.column("index").to_numpy())
            ep.append(t.column("episode_index").to_numpy())
            st.append(np.stack(t.column(state_key).to_numpy(zero_copy_only=False)))
        return cls(np.concatenate(idx), np.concatenate(ep), np.concatenate(st).astype(np.float32))

    def rows(self, index: Tensor) -> Tensor:
        """Rows of the given global frame indices, checking they exist. (B,) -> (B,)"""
        rows = index.long().cpu() - self.first_index
        if rows.min() < 0 or rows.max() >= len(self):
            raise IndexError(
                f"batch['index'] has values in [{int(index.min())}, {int(index.max())}] but the state table "
                f"covers [{self.first_index}, {self.first_index + len(self) - 1}]: the policy was built with "
                "another dataset's metadata."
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
        target = rows[:, None] + offsets  # (B, K)
        lo = self.episode_start[rows][:, None]
        hi = self.episode_end[rows][:, None]
        in_episode = (target >= lo) & (target <= hi)
        clamped = torch.maximum(torch.minimum(target, hi), lo)
        return self.states[clamped], in_episode

    def steps_into_episode(self, index: Tensor) -> Tensor:
        """(B,) frames since the start of each sample's episode."""
        rows = self.rows(index)
        return rows - self.episode_start[rows]
