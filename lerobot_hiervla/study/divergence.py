"""Training runs whose loss became non-finite: found from their state or log, and listed once set aside.

`Trainer` stops a run at its first nan/inf logged loss (training on from nan weights only spends budget) and
marks it `diverged` in its state. The study never evaluates it. A rerun with the same `--policy.*` flags is
refused. One with other flags (a lower learning rate) sets the run aside as `<run>.diverged-<k>` (folder, log,
ledger records) and trains it again from zero on its full budget.

Steps: LeRobot prints `step:` through `format_big_number`, so from step 1000 on the log says `step:1K`,
`step:2K`, ... A log line alone gives the step rounded to thousands there; `Trainer` and the probe record the
exact step, counted from the step their segment started at and its `--log_freq`.
"""

from __future__ import annotations

import json
import math
import re
import shlex
from pathlib import Path

from lerobot_hiervla.study.ledger import log_segments
from lerobot_hiervla.study.protocol import Layout


class TrainingDiverged(RuntimeError):
    pass


def train_log(layout: Layout, name: str) -> Path:
    return layout.logs / f"train_{name.replace('/', '_')}.log"


def policy_args(args: list[str]) -> list[str]:
    return [a for a in args if a.startswith("--policy.")]


LOSS = re.compile(r"\bloss:(-?[\d.]+(?:e[-+]?\d+)?|nan|inf|-inf)\b")
PRINTED_STEP = re.compile(r"\bstep:([\d.]+)([KMBTQ]?)(?=\s)")
SUFFIX_FACTOR = {"": 1, "K": 10**3, "M": 10**6, "B": 10**9, "T": 10**12, "Q": 10**15}


def loss_values(text: str) -> list[float]:
    """The `loss:` values lerobot-train printed in `text`, in order (one per --log_freq steps; nan/inf kept).
    Sub-losses (`flow_loss:`, ...) do not match: `\b` needs a non-word character before `loss`."""
    return [float(x) for x in LOSS.findall(text)]


def first_non_finite_index(losses: list[float]) -> int | None:
    return next((i for i, x in enumerate(losses) if not math.isfinite(x)), None)


def logged_step(start_step: int, log_freq: int, index: int) -> int:
    """The step of the `index`-th loss a segment that resumed at `start_step` logged: lerobot-train logs
    after each step that is a multiple of `log_freq`."""
    return (start_step // log_freq + 1 + index) * log_freq


def printed_step(line: str) -> int | None:
    """The step a lerobot-train log line shows (`step:740` -> 740, `step:2K` -> 2000: rounded to thousands)."""
    found = PRINTED_STEP.search(line)
    return None if found is None else round(float(found.group(1)) * SUFFIX_FACTOR[found.group(2)])


class NonFiniteWatch:
    """Finds the first nan/inf loss that a growing log prints after the watch is made. Each call reads only
    the bytes appended since the previous one (it runs at every heartbeat of a training that may log for
    hours). `index`: that loss's position among the losses printed since the watch began; None while all
    are finite."""

    def __init__(self, log: Path):
        self.log, self.offset = log, log.stat().st_size if log.is_file() else 0
        self.pending, self.seen, self.index = b"", 0, None

    def __call__(self) -> bool:
        if self.index is None and self.log.is_file():
            with self.log.open("rb") as f:
                f.seek(self.offset)
                chunk = f.read()
            self.offset += len(chunk)
            complete, _, self.pending = (self.pending + chunk).rpartition(b"\n")  # a half line waits for its end
            losses = loss_values(complete.decode(errors="replace"))
            found = first_non_finite_index(losses)
            self.index = None if found is None else self.seen + found
            self.seen += len(losses)
        return self.index is not None


def first_non_finite(log: Path) -> tuple[int | None, list[str]] | None:
    """(step, --policy.* flags) of the first nan/inf loss the run's log printed, the flags being those of the
    segment that started that training from zero (a resumed one is given none); None while all are finite.
    The step is the one the line shows (rounded to thousands from 1000 on)."""
    flags: list[str] = []
    for text in log_segments(log):
        command = shlex.split(text.splitlines()[0][2:])
        if "--resume=true" not in command:
            flags = policy_args(command)
        for line in text.splitlines():
            if first_non_finite_index(loss_values(line)) is not None:
                return printed_step(line), flags
    return None


def divergence(layout: Layout, name: str) -> dict | None:
    """{"at_step", "flags"} when run `name` diverged (its state says so, or its log shows a non-finite loss)."""
    state_path = layout.run(name) / "state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    if state.get("diverged"):
        return state["diverged"]
    found = first_non_finite(train_log(layout, name)) if layout.run(name).is_dir() else None
    return None if found is None else {"at_step": found[0], "flags": found[1]}


def diverged_runs(layout: Layout, policy: str) -> list[dict]:
    """The diverged runs of `policy` set aside by `Trainer` (folders `<run>.diverged-<k>`), oldest first, each
    with the flags it diverged with that its replacement run no longer has (`changed_flags`)."""
    found = []
    for d in sorted(layout.runs.glob(f"{policy}.diverged-*")) + sorted(layout.runs.glob(f"{policy}/*.diverged-*")):
        name = str(d.relative_to(layout.runs))
        found.append({"run": name, **(divergence(layout, name) or {})})
        replacement = layout.run(name.rsplit(".diverged-", 1)[0]) / "state.json"
        now = json.loads(replacement.read_text()).get("flags") if replacement.is_file() else None
        # None: the run that replaces it has not started, so which flags changed is not known yet
        found[-1]["changed_flags"] = None if now is None else [f for f in found[-1].get("flags") or [] if f not in now]
    return found
