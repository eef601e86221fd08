"""The `probe` step: each peer's learning rate chosen on the training data alone, before anything is evaluated.

For every policy and learning rate, `lerobot-train` runs a fixed number of steps with the study's flags and
the policy's own LR schedule; the score is the mean logged training loss over the last quarter of those
steps. While steps x batch stays below one pass over the training frames, a batch's frames are mostly new to
the run when its loss is logged (`frames_unseen` in `probe.json`); their episodes are not, since neighbouring
frames were trained on, so the score measures the fit to the training episodes, not generalisation to new ones.
The evaluation init states play no part. Each policy's default learning rate is always among the candidates, so the probe can only keep or beat
the default. Scores compare the learning rates of one policy, never two policies (their losses differ).

HierVLA trains in two stages from one command; its learning rates (`--policy.skill_stage_lr`,
`--policy.control_stage_lr`) are not probed here.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

from lerobot_hiervla.atomic_io import atomic_write_text
from lerobot_hiervla.study.ledger import Ledger, run_logged, tail
from lerobot_hiervla.study.protocol import Layout, Settings, base_policy, subprocess_env, train_flags
from lerobot_hiervla.study.train import last_segment, lerobot_train_command

# The config fields that set a policy's learning rate (ACT's backbone has its own, set to the same value).
LR_FIELDS = {"smolvla": ("optimizer_lr",), "act": ("optimizer_lr", "optimizer_lr_backbone"),
             "diffusion": ("optimizer_lr",)}
LOG_FREQ = 10
PROBE_FILE = "probe.json"


def default_lr(policy: str) -> float:
    """LeRobot's default learning rate of `policy` (read from its config class, not restated here)."""
    import lerobot.policies  # noqa: F401 - registers the policy config classes
    from lerobot.configs.policies import PreTrainedConfig

    return float(PreTrainedConfig.get_choice_class(policy)().optimizer_lr)


def lr_label(lr: float) -> str:
    """1e-05 -> "1e-5", 0.00025 -> "2.5e-4": short, exact to 7 digits, and the same on every rerun."""
    mantissa, exponent = f"{lr:.6e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def candidates(policy: str, lrs: list[float]) -> list[float]:
    return sorted({*map(float, lrs), default_lr(policy)})


def lr_flags(policy: str, lr: float) -> list[str]:
    return [f"--policy.{f}={lr_label(lr)}" for f in LR_FIELDS[policy]]


def logged_losses(log: Path) -> list[float]:
    """The `loss:` values of the newest segment of `log` (one per --log_freq steps; nan/inf kept)."""
    return [float(x) for x in re.findall(r"\bloss:(-?[\d.]+(?:e[-+]?\d+)?|nan|inf|-inf)\b", last_segment(log))]


def score(losses: list[float]) -> dict:
    """Mean of the last quarter of the logged losses; a non-finite loss anywhere marks the run diverged."""
    tail_n = max(1, len(losses) // 4)
    last = losses[-tail_n:]
    diverged = any(not math.isfinite(x) for x in losses)
    final = losses[-1] if losses and math.isfinite(losses[-1]) else None  # JSON has no nan
    return {"loss_last_quarter": None if diverged or not last else round(sum(last) / len(last), 4),
            "final_loss": final, "logged": len(losses), "diverged": diverged}


def train_frames(layout: Layout, settings: Settings) -> int:
    from lerobot_hiervla.study.data import training_records

    return sum(e["length"] for e in training_records(layout, settings))


class Prober:
    def __init__(self, settings: Settings, layout: Layout, ledger: Ledger, say=print):
        self.s, self.L, self.ledger, self.say = settings, layout, ledger, say

    def run_all(self) -> dict:
        bad = [p for p in self.s.policies if base_policy(p) not in LR_FIELDS]
        if bad:
            raise ValueError(f"--steps probe: no learning-rate probe for {bad}; it probes "
                             f"{', '.join(LR_FIELDS)} (give those with --policies)")
        if self.s.probe_steps < 4 * LOG_FREQ:
            raise ValueError(f"--probe-steps={self.s.probe_steps}: at least {4 * LOG_FREQ} (the score averages the "
                             f"last quarter of losses logged every {LOG_FREQ} steps)")
        frames = train_frames(self.L, self.s)
        samples = self.s.probe_steps * self.s.batch_size
        path = self.L.root / PROBE_FILE
        out = json.loads(path.read_text()) if path.is_file() else {}
        out.update(steps=self.s.probe_steps, batch_size=self.s.batch_size, train_frames=frames,
                   frames_unseen=samples < frames, score="mean logged training loss over the last quarter of the steps")
        runs = out.setdefault("runs", {})
        for policy in self.s.policies:
            for lr in candidates(policy, self.s.probe_lrs):
                runs.setdefault(policy, {})[lr_label(lr)] = self.run_one(policy, lr)
                atomic_write_text(path, json.dumps(out, indent=1))
        out["best"] = {}
        for policy in self.s.policies:
            scored = {k: r["loss_last_quarter"] for k, r in runs[policy].items()
                      if r["steps"] == self.s.probe_steps and r["loss_last_quarter"] is not None}
            if scored:
                out["best"][policy] = min(scored, key=scored.get)
        out["suggested_flags"] = [f"{p}={f}" for p, lr in out["best"].items() for f in lr_flags(p, float(lr))]
        atomic_write_text(path, json.dumps(out, indent=1))
        if not out["frames_unseen"]:
            self.say(f"[probe] {samples} samples >= {frames} training frames: later batches repeat frames that "
                     "were trained on, so the scores also measure memorisation")
        for p, lr in out["best"].items():
            self.say(f"[probe] {p}: lowest loss at lr {lr}; train with "
                     + " ".join(f"--policy-flag {p}={f}" for f in lr_flags(p, float(lr))))
        return out

    def run_one(self, policy: str, lr: float) -> dict:
        name = f"probe/{policy}/lr{lr_label(lr)}"
        run_dir = self.L.root / name
        result_path, heartbeat = run_dir / "result.json", run_dir / "segment.json"
        self.ledger.close_open_segment(heartbeat)
        if result_path.is_file():
            done = json.loads(result_path.read_text())
            if done["steps"] == self.s.probe_steps:
                self.say(f"[probe] {policy} lr {lr_label(lr)}: done earlier, skipped")
                return done
        out_dir = run_dir / "train"
        shutil.rmtree(out_dir, ignore_errors=True)  # a cut probe starts again: it is short, and has no checkpoint
        cmd = [*lerobot_train_command(self.s, self.L, [*train_flags(policy, self.s, self.L), *lr_flags(policy, lr)],
                                      out_dir),
               f"--steps={self.s.probe_steps}", f"--log_freq={LOG_FREQ}", "--save_checkpoint=false"]
        log = run_dir / "train.log"
        self.say(f"[probe] {policy} lr {lr_label(lr)}: {self.s.probe_steps} steps")
        rec = run_logged(cmd, log, subprocess_env(), self.ledger, {"run": name, "kind": "probe"}, heartbeat)
        if rec["returncode"] != 0:
            raise RuntimeError(f"lerobot-train failed for {name} (exit {rec['returncode']}); log {log}:\n{tail(log)}")
        result = {"lr": lr, "steps": self.s.probe_steps, "wall_s": rec["wall_s"], **score(logged_losses(log))}
        if result["logged"] < self.s.probe_steps // LOG_FREQ:
            raise RuntimeError(f"{name}: {result['logged']} losses logged, expected {self.s.probe_steps // LOG_FREQ} "
                               f"(one per {LOG_FREQ} steps); log {log}")
        atomic_write_text(result_path, json.dumps(result, indent=1))
        shutil.rmtree(out_dir, ignore_errors=True)  # nothing in it is used again
        return result
