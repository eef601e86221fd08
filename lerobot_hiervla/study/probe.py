"""The `probe` step: each peer's learning rate chosen on the training data alone, before anything is evaluated.

For every policy and learning rate, `lerobot-train` runs a fixed number of steps with the study's flags and
the policy's own LR schedule; the score is the mean logged training loss over the last quarter of those
steps. While steps x batch stays below one pass over the training frames, a batch's frames are mostly new to
the run when its loss is logged (`frames_unseen` per policy in `probe.json`); their episodes are not, since neighbouring
frames were trained on, so the score measures the fit to the training episodes, not generalisation to new ones.
The evaluation init states play no part. Each policy's default learning rate is always among the candidates, so the probe can only keep or beat
the default. Scores compare the learning rates of one policy, never two policies (their losses differ).

A low loss does not show that a model uses its inputs: at a high rate ACT's loss fell fast to a plateau while its
output collapsed to one action whatever the observation. So each finished run's last checkpoint also replays
recorded episodes (`replay.replay_actions`: the validation episodes when `--val-episodes` holds some out,
else training episodes), and the choice is the lowest score among the runs whose replayed arm actions are
closer to the recorded ones than always-zero motion is. A rate that fails this is reported, never chosen.

A probe run saves a checkpoint every quarter of its steps (only the newest is kept). A cut run resumes from
it with `lerobot-train --resume=true`, whose data order continues sample-exactly, and its score joins the
losses each segment logged up to where the next one resumed (`segments` in `plan.json`), so a cut run
scores as if it had not been cut. A run that logs a nan/inf loss is stopped there (diverged). A Diffusion
Policy run is ~95 minutes on a 2-core CPU: without this, a run cut near its end would start again from zero.

HierVLA trains in two stages from one command; its learning rates (`--policy.skill_stage_lr`,
`--policy.control_stage_lr`) are not probed here.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

from lerobot_hiervla.atomic_io import atomic_write_text
from lerobot_hiervla.study.divergence import NonFiniteWatch, first_non_finite_index, loss_values
from lerobot_hiervla.study.ledger import Ledger, log_segments, run_logged, tail
from lerobot_hiervla.study.protocol import (EVAL_OVERRIDES, REPO_ID, Layout, Settings, base_policy, bin_path,
                                            subprocess_env, train_flags, training_episodes)
from lerobot_hiervla.study.replay import replay_actions
from lerobot_hiervla.study.run_checkpoints import checkpoints, last_checkpoint
from lerobot_hiervla.study.train import lerobot_train_command

# The config fields that set a policy's learning rate (ACT's backbone has its own, set to the same value).
LR_FIELDS = {"smolvla": ("optimizer_lr",), "act": ("optimizer_lr", "optimizer_lr_backbone"),
             "diffusion": ("optimizer_lr",)}
LOG_FREQ = 10
PROBE_FILE = "probe.json"
PROBE_CHECKPOINTS = 4  # checkpoints per probe run: a cut run loses at most a quarter of its steps
REPLAY_EPISODES_PER_TASK = 2
REPLAY_FRAMES = 100  # per episode: the approach and grasp, where a collapsed model already fails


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


def logged_losses(log: Path, segments: list[dict]) -> list[float]:
    """The losses of one probe run at steps LOG_FREQ, 2 LOG_FREQ, ..., joined over the log segments it ran
    in. `segments`: [{"log_index", "start_step"}, ...] in order; a segment counts up to the step the next one
    resumed from (what it logged after its last checkpoint was trained again by the next). Earlier, unrelated
    segments of the same log (a run restarted from zero) are not listed, so they do not count."""
    texts = log_segments(log)
    out: list[float] = []
    for seg, nxt in zip(segments, [*segments[1:], None]):
        losses = loss_values(texts[seg["log_index"]]) if seg["log_index"] < len(texts) else []
        out += losses if nxt is None else losses[:(nxt["start_step"] - seg["start_step"]) // LOG_FREQ]
    return out


def score(losses: list[float]) -> dict:
    """Mean of the last quarter of the logged losses; a non-finite loss anywhere marks the run diverged, and
    `non_finite_at_step` says where (the losses are those of steps LOG_FREQ, 2 LOG_FREQ, ...)."""
    tail_n = max(1, len(losses) // 4)
    last = losses[-tail_n:]
    first_bad = first_non_finite_index(losses)
    final = losses[-1] if losses and math.isfinite(losses[-1]) else None  # JSON has no nan
    out = {"loss_last_quarter": None if first_bad is not None or not last else round(sum(last) / len(last), 4),
           "final_loss": final, "logged": len(losses), "diverged": first_bad is not None}
    if first_bad is not None:
        out["non_finite_at_step"] = (first_bad + 1) * LOG_FREQ
    return out


def choose(runs: dict, steps: int) -> str | None:
    """The learning rate (label) with the lowest score among the finite runs at `steps` whose replay beats
    zero motion (a run scored before runs were replayed has no replay and is judged on its score); None if
    there is none."""
    usable = {lr: r["loss_last_quarter"] for lr, r in runs.items()
              if r["steps"] == steps and r["loss_last_quarter"] is not None
              and (r.get("replay") is None or r["replay"]["beats_zero_motion"])}
    return min(usable, key=usable.get) if usable else None


def probe_save_freq(steps: int) -> int:
    """A multiple of LOG_FREQ near steps / PROBE_CHECKPOINTS: a resumed segment then logs at the same steps
    as an uncut run, so the joined losses line up."""
    return max(1, steps // (PROBE_CHECKPOINTS * LOG_FREQ)) * LOG_FREQ


def keep_newest_checkpoint(out: Path) -> int:
    """Delete every complete checkpoint but the newest (a probe resumes from it and keeps no weights);
    returns the newest step (0: none yet). Used as the heartbeat's progress, so it runs while training."""
    done = checkpoints(out)
    for step, model in done.items():
        if step < max(done):
            shutil.rmtree(model.parent, ignore_errors=True)
    return max(done, default=0)


def train_frames(layout: Layout, settings: Settings) -> int:
    from lerobot_hiervla.study.data import training_records

    return sum(e["length"] for e in training_records(layout, settings))


def per_policy(probe: dict) -> dict:
    """`probe.json` with `steps` and `frames_unseen` per policy: each policy may be probed by its own
    invocation, at its own step count (a slow one at fewer steps), without undoing another's choice. Files
    written when both were one value for the whole probe are converted."""
    probe.setdefault("runs", {})
    for key in ("steps", "frames_unseen"):
        if not isinstance(probe.get(key), dict):
            probe[key] = {p: probe[key] for p in probe["runs"]} if key in probe else {}
    return probe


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
        out = per_policy(json.loads(path.read_text())) if path.is_file() else per_policy({})
        runs = out["runs"]
        out.update(batch_size=self.s.batch_size, train_frames=frames,
                   score="mean logged training loss over the last quarter of the steps",
                   choice="the lowest score among the runs whose replay beats zero motion")
        out.setdefault("best", {})
        for policy in self.s.policies:
            out["steps"][policy], out["frames_unseen"][policy] = self.s.probe_steps, samples < frames
            for lr in candidates(policy, self.s.probe_lrs):
                runs.setdefault(policy, {})[lr_label(lr)] = self.run_one(policy, lr)
                atomic_write_text(path, json.dumps(out, indent=1))
            out["best"].pop(policy, None)
            choice = choose(runs[policy], self.s.probe_steps)
            if choice:
                out["best"][policy] = choice
            self.report_rejected(policy, runs[policy])
        out["suggested_flags"] = [f"{p}={f}" for p, lr in out["best"].items() for f in lr_flags(p, float(lr))]
        atomic_write_text(path, json.dumps(out, indent=1))
        if samples >= frames:
            self.say(f"[probe] {samples} samples >= {frames} training frames: later batches repeat frames that "
                     "were trained on, so the scores also measure memorisation")
        for p in self.s.policies:
            if p in out["best"]:
                lr = out["best"][p]
                self.say(f"[probe] {p}: lowest loss (of the rates that beat zero motion) at lr {lr}; train with "
                         + " ".join(f"--policy-flag {p}={f}" for f in lr_flags(p, float(lr))))
            elif any(not r["diverged"] for r in runs[p].values() if r["steps"] == self.s.probe_steps):
                self.say(f"[probe] {p}: no learning rate's model beat zero motion in the replay at "
                         f"{self.s.probe_steps} steps; probe longer (--probe-steps) or at other rates")
            else:
                self.say(f"[probe] {p}: every learning rate diverged at {self.s.probe_steps} steps; try lower ones")
        return out

    def report_rejected(self, policy: str, runs: dict) -> None:
        for lr, r in sorted(runs.items(), key=lambda kv: float(kv[0])):
            rp = r.get("replay")
            if r["steps"] == self.s.probe_steps and rp and not rp["beats_zero_motion"]:
                self.say(f"[probe] {policy} lr {lr}: score {r['loss_last_quarter']}, but its replayed arm error "
                         f"{rp['arm_err']} is not below zero motion's {rp['zero_motion_err']}: not chosen")
            elif r["steps"] == self.s.probe_steps and r["loss_last_quarter"] is not None and rp is None:
                self.say(f"[probe] {policy} lr {lr}: scored before runs were replayed (no replay); judged on its "
                         "score alone")

    def replay(self, policy: str, checkpoint: Path) -> dict:
        """The replay of a probe run's last checkpoint, on held-out episodes when there is a validation split,
        with the policy's evaluation overrides (it is judged as it would be evaluated)."""
        train = training_episodes(self.L, self.s)
        if train is None:
            allowed, on = None, "training episodes (no validation split)"
        else:
            from lerobot_hiervla.study.data import recorded_episodes

            allowed = {e["episode_index"] for e in recorded_episodes(self.L)} - set(train)
            on = "validation episodes (held out of training)"
        return {"on": on, **replay_actions(checkpoint, REPO_ID, self.L.data, episodes_per_task=REPLAY_EPISODES_PER_TASK,
                                           frames=REPLAY_FRAMES, allowed_episodes=allowed,
                                           overrides=EVAL_OVERRIDES.get(base_policy(policy), []))}

    def run_one(self, policy: str, lr: float) -> dict:
        name = f"probe/{policy}/lr{lr_label(lr)}"
        run_dir = self.L.root / name
        result_path, heartbeat, plan_path = run_dir / "result.json", run_dir / "segment.json", run_dir / "plan.json"
        plan = json.loads(plan_path.read_text()) if plan_path.is_file() else None
        killed = self.ledger.close_open_segment(heartbeat)
        if plan and killed:  # the segment a killed study left: its time up to the last beat
            plan["segments"][-1]["wall_s"] = killed["wall_s"]
        if result_path.is_file():
            done = json.loads(result_path.read_text())
            if done["steps"] == self.s.probe_steps:
                self.say(f"[probe] {policy} lr {lr_label(lr)}: done earlier, skipped")
                return done
        out_dir, log = run_dir / "train", run_dir / "train.log"
        scored_path = run_dir / "scored.json"  # trained and scored, its replay still to run (a cut came between)
        if scored_path.is_file() and last_checkpoint(out_dir) is not None:
            scored = json.loads(scored_path.read_text())
            if scored["steps"] == self.s.probe_steps:
                return self.finish(policy, lr, scored, out_dir, result_path)
        steps, save_freq = self.s.probe_steps, probe_save_freq(self.s.probe_steps)
        last = last_checkpoint(out_dir)
        segment = {"log_index": len(log_segments(log)), "start_step": 0}  # the index run_logged's next one gets
        if plan is None or plan["steps"] != steps or last is None:
            shutil.rmtree(out_dir, ignore_errors=True)  # nothing to resume (or another step count): from zero
            plan = {"lr": lr, "steps": steps, "save_freq": save_freq, "segments": [segment]}
            cmd = [*lerobot_train_command(self.s, self.L, [*train_flags(policy, self.s, self.L),
                                                           *lr_flags(policy, lr)], out_dir),
                   f"--steps={steps}", f"--log_freq={LOG_FREQ}", f"--save_freq={save_freq}"]
            self.say(f"[probe] {policy} lr {lr_label(lr)}: {steps} steps")
        else:
            segment["start_step"] = keep_newest_checkpoint(out_dir)
            plan["segments"].append(segment)
            cmd = [bin_path("lerobot-train"), "--resume=true", f"--config_path={last / 'train_config.json'}",
                   f"--steps={steps}", f"--log_freq={LOG_FREQ}", f"--save_freq={plan['save_freq']}"]
            self.say(f"[probe] {policy} lr {lr_label(lr)}: resume at step {segment['start_step']}/{steps}")
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(plan_path, json.dumps(plan, indent=1))
        # A nan/inf loss stops the run: training on from non-finite weights only spends the CPU, and the run
        # scores as diverged either way. The earlier segments stopped at theirs, so only this one is watched.
        rec = run_logged(cmd, log, subprocess_env(), self.ledger, {"run": name, "kind": "probe"}, heartbeat,
                         progress=lambda: keep_newest_checkpoint(out_dir), stop_when=NonFiniteWatch(log))
        segment["wall_s"] = rec["wall_s"]
        atomic_write_text(plan_path, json.dumps(plan, indent=1))
        if rec["returncode"] != 0 and not rec["stopped_early"]:
            raise RuntimeError(f"lerobot-train failed for {name} (exit {rec['returncode']}); log {log}:\n{tail(log)}")
        result = {"lr": lr, "steps": steps, "wall_s": round(sum(s.get("wall_s", 0.0) for s in plan["segments"]), 1),
                  "segments": len(plan["segments"]), **score(logged_losses(log, plan["segments"]))}
        if rec["stopped_early"]:  # diverged: what it would log from non-finite weights cannot change its score
            self.say(f"[probe] {policy} lr {lr_label(lr)}: non-finite loss at step {result['non_finite_at_step']}; "
                     "stopped there (diverged)")
        elif result["logged"] != steps // LOG_FREQ:
            raise RuntimeError(f"{name}: {result['logged']} losses logged, expected {steps // LOG_FREQ} "
                               f"(one per {LOG_FREQ} steps); log {log}")
        else:
            atomic_write_text(scored_path, json.dumps(result, indent=1))
            return self.finish(policy, lr, result, out_dir, result_path)
        atomic_write_text(result_path, json.dumps(result, indent=1))
        shutil.rmtree(out_dir, ignore_errors=True)  # nothing in it is used again (non-finite weights)
        return result

    def finish(self, policy: str, lr: float, result: dict, out_dir: Path, result_path: Path) -> dict:
        """Replay the finished run's last checkpoint, write its result, and delete its weights."""
        model = checkpoints(out_dir).get(self.s.probe_steps)
        if model is None:
            raise RuntimeError(f"probe {policy} lr {lr_label(lr)}: no checkpoint at its last step "
                               f"{self.s.probe_steps} in {out_dir} to replay")
        self.say(f"[probe] {policy} lr {lr_label(lr)}: replaying recorded episodes through its last checkpoint")
        result = {**result, "replay": self.replay(policy, model)}
        atomic_write_text(result_path, json.dumps(result, indent=1))
        (result_path.parent / "scored.json").unlink(missing_ok=True)
        shutil.rmtree(out_dir, ignore_errors=True)  # nothing in it is used again
        return result
