"""Per-episode inference counters and latency, for `make demo`, benchmarks and users' own logs.

`lerobot-eval` prints success only; set `HIERVLA_STATS_PATH=/some/file.json` and the policy writes, after
every finished episode and at exit, one JSON document with each episode's steps, VLM calls, low-level
calls and `select_action` latency (median / p90 / mean, ms; preprocessing excluded).
"""

from __future__ import annotations

import atexit
import json
import os
import statistics


def summarise(latencies_s: list[float]) -> dict[str, float]:
    if not latencies_s:
        return {"median_ms": 0.0, "p90_ms": 0.0, "mean_ms": 0.0}
    ms = sorted(x * 1e3 for x in latencies_s)
    return {
        "median_ms": statistics.median(ms),
        "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))],
        "mean_ms": sum(ms) / len(ms),
    }


class EpisodeTelemetry:
    def __init__(self):
        self.episodes: list[dict] = []
        self._new()
        self.path = os.environ.get("HIERVLA_STATS_PATH")
        if self.path:
            atexit.register(self.end_episode)

    def _new(self):
        self.latencies: list[float] = []
        self.vlm_calls = 0
        self.low_level_calls = 0

    def step(self, seconds: float, vlm: bool, low_level: bool) -> None:
        self.latencies.append(seconds)
        self.vlm_calls += int(vlm)
        self.low_level_calls += int(low_level)

    def end_episode(self) -> None:
        if not self.latencies:
            return
        self.episodes.append(
            {"steps": len(self.latencies), "vlm_calls": self.vlm_calls, "low_level_calls": self.low_level_calls,
             **summarise(self.latencies)}
        )
        self._new()
        if self.path:
            tmp = f"{self.path}.tmp"
            with open(tmp, "w") as f:
                json.dump({"episodes": self.episodes}, f, indent=1)
            os.replace(tmp, self.path)
