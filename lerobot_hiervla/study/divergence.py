"""Training runs whose loss became non-finite: found from their state or log, and listed once set aside.

`Trainer` stops a run at its first nan/inf logged loss (training on from nan weights only spends budget) and
marks it `diverged` in its state. The study never evaluates it. A rerun with the same `--policy.*` flags is
refused. One with other flags (a lower learning rate) sets the run aside as `<run>.diverged-<k>` (folder, log,
ledger records) and trains it again from zero on its full budget.
"""

from __future__ import annotations

import json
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


def first_non_finite(log: Path) -> tuple[int, list[str]] | None:
    """(step, --policy.* flags) of the first nan/inf loss the run's log printed, the flags being those of the
    segment that started that training from zero (a resumed one is given none); None while all are finite."""
    flags: list[str] = []
    for text in log_segments(log):
        command = shlex.split(text.splitlines()[0][2:])
        if "--resume=true" not in command:
            flags = policy_args(command)
        found = re.search(r"\bstep:(\d+)\b[^\n]*?\bloss:(?:nan|-?inf)\b", text)
        if found:
            return int(found.group(1)), flags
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
    """The diverged runs of `policy` set aside by `Trainer` (folders `<run>.diverged-<k>`), oldest first."""
    found = []
    for d in sorted(layout.runs.glob(f"{policy}.diverged-*")) + sorted(layout.runs.glob(f"{policy}/*.diverged-*")):
        name = str(d.relative_to(layout.runs))
        found.append({"run": name, **(divergence(layout, name) or {})})
        replacement = layout.run(name.rsplit(".diverged-", 1)[0]) / "state.json"
        now = json.loads(replacement.read_text()).get("flags", []) if replacement.is_file() else []
        found[-1]["changed_flags"] = [f for f in found[-1].get("flags") or [] if f not in now]
    return found
