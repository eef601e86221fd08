"""The complete checkpoints of a `lerobot-train` output dir, and the pruning that keeps a study's disk use small
(resuming needs only the newest optimizer state; the learning curve needs every regular checkpoint's weights)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def checkpoints(out: Path) -> dict[int, Path]:
    """{step: pretrained_model folder} of the complete checkpoints of a lerobot-train output dir.

    lerobot-train moves `checkpoints/last` only after a checkpoint is fully written, so a folder newer
    than its target may be a save cut short by a kill: only steps up to `last` count.
    """
    last = out / "checkpoints" / "last"
    if not last.is_symlink() and not last.is_dir():
        return {}
    newest = _step(last.resolve())
    found = {}
    for d in (out / "checkpoints").glob("[0-9]*"):
        step = _step(d)
        if step is not None and newest is not None and step <= newest and (d / "pretrained_model").is_dir():
            found[step] = d / "pretrained_model"
    return dict(sorted(found.items()))


def _step(d: Path) -> int | None:
    state = d / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"] if state.is_file() else None


def prune_optimizer_states(out: Path) -> None:
    """Delete the optimizer state of every complete checkpoint but the newest (resuming needs only that one;
    Diffusion Policy's is 2.2 GB per checkpoint). Intermediate checkpoints keep their weights for the curve."""
    done = checkpoints(out)
    for step, model in done.items():
        if step < max(done):
            (model.parent / "training_state" / "optimizer_state.safetensors").unlink(missing_ok=True)


def prune_extra_checkpoints(out: Path, state: dict) -> None:
    """Delete the checkpoints a short segment saved only to be measured at (`state["extra_checkpoints"]`)
    once a newer checkpoint is complete: the learning curve evaluates the run's regular checkpoints."""
    done = checkpoints(out)
    newest = max(done, default=0)
    for step in [s for s in state.get("extra_checkpoints", []) if s < newest]:
        if step in done:
            shutil.rmtree(done[step].parent)
        state["extra_checkpoints"].remove(step)


def last_checkpoint(out: Path) -> Path | None:
    """`checkpoints/last/pretrained_model` once a checkpoint is complete."""
    last = out / "checkpoints" / "last" / "pretrained_model"
    return last if checkpoints(out) and (last / "train_config.json").is_file() else None
