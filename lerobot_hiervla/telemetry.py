"""Per-episode inference state, counters and latency, for `make quickstart`, benchmarks and users' own logs.

`lerobot-eval` prints success only; set `HIERVLA_STATS_PATH=/some/file.json` and the policy writes, after
every finished episode and at exit, one JSON document with each episode's steps, VLM calls, low-level
calls and `select_action` latency (median / p90 / mean, ms; preprocessing excluded).

`lerobot-eval --env.max_parallel_tasks=N` runs tasks in threads that share one policy object, so the policy
keeps one `EpisodeState` per thread: parallel tasks never see each other's step counter, skill, queue or
history, and each finished episode is recorded on its own.
"""

from __future__ import annotations

import json
import os
import statistics
import threading
from collections import deque
from dataclasses import dataclass, field

from torch import Tensor

from lerobot_hiervla.atomic_io import atomic_write_text


def summarise(latencies_s: list[float]) -> dict[str, float]:
    if not latencies_s:
        return {"median_ms": 0.0, "p90_ms": 0.0, "mean_ms": 0.0}
    ms = sorted(x * 1e3 for x in latencies_s)
    return {
        "median_ms": statistics.median(ms),
        "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))],
        "mean_ms": sum(ms) / len(ms),
    }


@dataclass
class EpisodeState:
    """What `select_action` remembers within one episode (of one thread)."""

    history_length: int
    step: int = 0  # control steps taken
    z: Tensor | None = None  # the current horizon's skill (B, d)
    queue: deque = field(default_factory=deque)  # queued actions, each (B, A)
    history: deque = field(init=False)  # recent state features, each (B, F), oldest first
    noise: object = None  # torch.Generator of this episode's flow-matching noise
    pending: object = None  # concurrent.futures.Future of the next horizon's skill (skill prefetch)
    latencies: list = field(default_factory=list)
    vlm_calls: int = 0
    low_level_calls: int = 0

    def __post_init__(self):
        self.history = deque(maxlen=self.history_length)

    def summary(self) -> dict:
        return {"steps": self.step, "vlm_calls": self.vlm_calls, "low_level_calls": self.low_level_calls,
                **summarise(self.latencies)}


class EpisodeTelemetry:
    """Finished episodes' summaries, written to `HIERVLA_STATS_PATH` (atomically) when it is set."""

    def __init__(self):
        self.episodes: list[dict] = []
        self.path = os.environ.get("HIERVLA_STATS_PATH")
        self._lock = threading.Lock()

    def record(self, episode: EpisodeState) -> None:
        if not episode.step:
            return
        with self._lock:
            self.episodes.append(episode.summary())
            if self.path:
                atomic_write_text(self.path, json.dumps({"episodes": self.episodes}, indent=1))

    def record_all(self, episodes: dict) -> None:
        """Record every episode still in `episodes` (thread id -> state), and empty it."""
        for state in list(episodes.values()):
            self.record(state)
        episodes.clear()

    def __getstate__(self):  # a lock cannot be copied; a copy gets its own
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()
