"""The `train` step: every policy trained by `lerobot-train` for the same wall-clock budget, resumably.

Turning minutes into steps: each run starts with a short calibration segment (`CALIB_STEPS` steps, logged
every step, one checkpoint). Its per-step time and start-up cost give the step count that fits the rest of
the budget; training then resumes from that checkpoint with `--steps=<target>` (LR schedules are built for
the target; only the calibration steps ran under a schedule scaled to themselves) and `--save_freq` giving
`n_checkpoints` checkpoints. At each checkpoint the pace since the previous one is measured; a plan that
would overrun the budget, or end more than 10 % short of it, is corrected there (up to `MAX_REPLANS`
restarts); a short segment whose next regular checkpoint is beyond its first half saves every quarter to half
of itself, so it too is measured and corrected (those extra checkpoints are deleted once a newer one exists). A deadline
stops the trainer when the budget is spent, keeping the last checkpoint; the training it cut after that
checkpoint is in no model, so that time is given back once (`refund_s` in the state) and the run resumes
from the checkpoint with the steps that fit; a segment cut by the study's end before the run's first checkpoint
is given back whole (the run starts again from zero). Before any segment resumes, a plan that would overrun the budget at
the pace measured so far is shortened to fit (free then: the segment pays its start-up either way; left alone,
the deadline would cut the overrun after the last checkpoint). A rerun resumes with
`--resume=true --config_path=<run>/train/checkpoints/last/...`.

`<run>/state.json` holds the plan (target steps, save frequency, measured step time) and, once finished,
`done` with the steps reached; `<run>/checkpoint_times.json` the training wall-clock at which each
checkpoint appeared (for the learning curve).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import statistics
import time
from pathlib import Path

from lerobot_hiervla.atomic_io import atomic_write_text
from lerobot_hiervla.study.divergence import (
    NonFiniteWatch, TrainingDiverged, divergence, logged_step, policy_args, train_log,
)
from lerobot_hiervla.study.ledger import Ledger, log_segments, mean_steal, run_logged, tail
from lerobot_hiervla.study.protocol import (
    HIERVLA_STAGE1_SHARE, REPO_ID, SHARED_STAGE1, Layout, Settings, base_policy, bin_path, hiervla_stage_flags,
    subprocess_env, train_flags, training_episodes,
)
from lerobot_hiervla.study.run_checkpoints import (
    checkpoints, last_checkpoint, prune_extra_checkpoints, prune_optimizer_states,
)

CALIB_STEPS = 40  # 5 with --quick
CALIB_WARMUP = 15  # calibration steps left out of the step time (first batches, allocator, caches warming up)
SAFETY = 0.95  # fraction of the remaining budget the step count is planned for
LOG_FREQ = 25
MAX_REPLANS = 3  # restarts a run may spend correcting its plan (each pays the start-up again)
# A plan that would end short of the budget is lengthened only when it is off by more than this: this machine's
# pace varies by 10-20 % between stretches of one run, and a correction inside that noise only pays a restart.
# A plan that would overrun is always shortened: left alone, the deadline cuts it and every step since its last
# checkpoint is lost, which costs more than a restart's start-up.
REPLAN_TOLERANCE = 0.10
# ... and only from a stretch of at least this share of the segment's planned steps (a checkpoint a few steps
# after a restart measures the start-up's slow first steps, not the pace).
MIN_PACE_STRETCH = 0.10
# Steal above this share is said when a segment ends (and in the report): the budget is wall-clock, so other
# guests on the host take steps from the run, and a comparison with a run on an idle machine is not equal budget.
STEAL_NOTICE = 0.05


def segment_save_freq(step_now: int, target: int, save_freq: int) -> int:
    """`--save_freq` for a segment resuming at `step_now` towards `target`: the run's own, unless its next
    checkpoint would come after the segment's first half (a short top-up after a cut or a correction); then
    one that saves first between a quarter and a half of the way and every such stretch after it. The first
    checkpoint of a segment is where its pace is measured and its plan corrected (it must not come a step
    or two in, where the pace is the start-up's), and a deadline can then cut no more than that stretch.
    lerobot-train saves at multiples of `--save_freq`, so the first one depends on `step_now`."""
    span = target - step_now
    if span <= 3 or save_freq - step_now % save_freq <= span / 2:
        return save_freq
    for freq in range(math.ceil(span / 4), math.ceil(span / 2) + 1):
        if freq - step_now % freq >= span / 4:
            return freq
    return math.ceil(span / 3)


def last_segment(log: Path) -> str:
    """The output of the newest segment in a run's log (all of it if it has no `$ <command>` line)."""
    segments = log_segments(log)
    return segments[-1] if segments else log.read_text()


def step_seconds(log: Path, warmup: int = CALIB_WARMUP) -> float | None:
    """Median (update + data) seconds per step of the newest segment, logged with --log_freq=1, its first
    `warmup` steps skipped: the first steps of a run are not its steady pace (faster or slower by ~20 %)."""
    times = [float(a) + float(b) for a, b in re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", last_segment(log))]
    times = times[warmup:] or times
    return statistics.median(times) if times else None


def skill_cache_build_s(cache_dir: Path, since_unix: float) -> float:
    """Seconds spent building HierVLA's stage-2 skill caches that were finished after `since_unix` (the
    calibration segment's start), from the build records the cache writes beside itself. A resumed segment
    reads the cache back instead, so this part of the start-up is paid only once."""
    from lerobot_hiervla.skill_cache import build_record_path

    total = 0.0
    for cache in sorted(Path(cache_dir).glob("*.safetensors")):
        record_path = build_record_path(cache)
        if record_path.is_file():
            record = json.loads(record_path.read_text())
            if record["finished_unix"] >= since_unix:
                total += float(record["build_s"])
    return total


def replans(state: dict) -> int:
    """Plan corrections made so far (older states: a `replanned` flag for the one they allowed)."""
    return state.get("replans", 1 if state.get("replanned") else 0)


def checkpoint_pace(ckpt_times: dict) -> float | None:
    """Seconds per step between the last two checkpoints (`{step: budget seconds when it appeared}`)."""
    pts = sorted((int(k), float(v)) for k, v in ckpt_times.items())
    if len(pts) < 2 or pts[-1][0] <= pts[-2][0]:
        return None
    return (pts[-1][1] - pts[-2][1]) / (pts[-1][0] - pts[-2][0])


def fitted_target(step_now: int, train_s: float, per_step_s: float | None) -> int | None:
    """The last step that `train_s` seconds of training at `per_step_s` reach from `step_now`, planned with the
    `SAFETY` margin; None without a pace to plan with."""
    if not per_step_s or per_step_s <= 0:
        return None
    return step_now + max(0, int(train_s / per_step_s * SAFETY))


def plan_steps(budget_s: float, calib_wall_s: float, step_now: int, per_step_s: float,
               one_off_s: float = 0.0) -> tuple[int, float]:
    """(target steps, start-up seconds) for the rest of a run's budget after its calibration segment.

    The calibration's wall time beyond its steps is start-up (imports, dataset, model), which the resumed
    segment pays again, except `one_off_s` of work it does not repeat (the skill cache build).
    """
    startup = max(0.0, calib_wall_s - step_now * per_step_s - one_off_s)
    left = budget_s - calib_wall_s - startup
    return fitted_target(step_now, left, per_step_s), startup


def lerobot_train_command(settings: Settings, layout: Layout, flags: list[str], output_dir: Path) -> list[str]:
    """`lerobot-train` with a policy's `flags` on the study's training episodes (every run and probe alike)."""
    data = [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={layout.data}"]
    eps = training_episodes(layout, settings)
    if eps is not None:
        data.append(f"--dataset.episodes=[{','.join(map(str, eps))}]")
    return [bin_path("lerobot-train"), *flags, *data, f"--batch_size={settings.batch_size}", "--num_workers=1",
            "--wandb.enable=false", f"--seed={settings.seed}", f"--output_dir={output_dir}"]


class Trainer:
    def __init__(self, settings: Settings, layout: Layout, ledger: Ledger, say=print):
        self.s, self.L, self.ledger, self.say = settings, layout, ledger, say

    # ------------------------------------------------------------------------------------------- one run
    def run(self, name: str, flags: list[str], budget_s: float, steps: int | None = None) -> dict:
        """Train run `name` (a folder under runs/) within `budget_s` wall seconds, or for exactly `steps` steps
        when given (else `--fixed-steps`, when set); returns its state."""
        run_dir = self.L.run(name)
        out, heartbeat, state_path = run_dir / "train", run_dir / "segment.json", run_dir / "state.json"
        run_dir.mkdir(parents=True, exist_ok=True)
        self.ledger.close_open_segment(heartbeat)
        diverged = divergence(self.L, name)
        if diverged:
            if diverged.get("flags") == policy_args(flags):  # the same flags would diverge again
                raise TrainingDiverged(self._diverged_message(name, diverged))
            self._set_aside(name, diverged)  # other flags (a lower learning rate): trained again from zero
            run_dir.mkdir(parents=True)
        state = json.loads(state_path.read_text()) if state_path.exists() else {}
        times_path = run_dir / "checkpoint_times.json"
        ckpt_times = json.loads(times_path.read_text()) if times_path.exists() else {}
        newest = max(checkpoints(out), default=0)
        if state.get("done") and state.get("finished_by") == "budget" and self._cut_tail(name, state, ckpt_times,
                                                                                           newest)[0]:
            state["done"] = False  # its deadline cut training after the last checkpoint: reopened for the refund
        if state.get("done"):
            self.say(f"[train] {name}: done earlier ({state['steps_reached']} steps, {state['wall_s']:.0f}s), skipped")
            return state
        env = subprocess_env()
        log = train_log(self.L, name)
        state.setdefault("flags", flags)
        fixed = steps if steps is not None else self.s.fixed_steps
        calib = 5 if self.s.quick else CALIB_STEPS

        def save_state():
            atomic_write_text(state_path, json.dumps(state, indent=1))

        def progress(spent_before: float, seg_start: float):
            def beat():
                for step in checkpoints(out):
                    if str(step) not in ckpt_times:
                        ckpt_times[str(step)] = round(spent_before + time.time() - seg_start, 1)
                        times_path.write_text(json.dumps(ckpt_times, indent=1))
                        prune_optimizer_states(out)
                return max(checkpoints(out), default=0)
            return beat

        def segment(cmd: list[str], kind: str, deadline: float | None, start_step: int, log_freq: int,
                    stop_when=None):
            spent = self.ledger.wall_s(name)
            watch = NonFiniteWatch(log)  # this segment's output: the earlier ones were checked when they ran

            def stop() -> bool:  # a non-finite loss ends the run: training on from nan weights only spends budget
                return watch() or bool(stop_when and stop_when())

            rec = run_logged(cmd, log, env, self.ledger, {"run": name, "kind": kind}, heartbeat, deadline,
                             progress(spent, time.time()), stop_when=stop)
            if watch():
                state["diverged"] = {"at_step": logged_step(start_step, log_freq, watch.index),
                                     "flags": policy_args(flags), "last_checkpoint": max(checkpoints(out), default=0)}
                save_state()
                raise TrainingDiverged(self._diverged_message(name, state["diverged"]))
            if rec["returncode"] != 0 and not (rec["stopped_at_deadline"] or rec["stopped_early"]):
                raise RuntimeError(f"lerobot-train failed for {name} (exit {rec['returncode']}); log {log}:\n"
                                   + tail(log))
            if (rec.get("cpu_steal") or 0) >= STEAL_NOTICE:
                self.say(f"[train] {name}: the hypervisor gave {100 * rec['cpu_steal']:.0f} % of this machine's CPU "
                         f"time to other guests during this {rec['wall_s']:.0f} s segment (steal): the wall-clock "
                         "budget buys fewer steps than on an idle machine")
            return rec

        base = lerobot_train_command(self.s, self.L, flags, out)
        restarts = 0
        while True:
            last = last_checkpoint(out)
            step_now = max(checkpoints(out), default=0)
            self._refund_cut_tail(name, state, ckpt_times, step_now, budget_s, save_state)
            budget_now = budget_s + state.get("refund_s", 0.0)  # the budget plus any time given back
            remaining = budget_now - self.ledger.wall_s(name)
            target = state.get("target_steps")
            if target is None and last is not None and fixed is None:  # calibrated: plan the rest
                per_step = step_seconds(log, 0 if self.s.quick else CALIB_WARMUP) or 1.0
                calib_wall = self.ledger.wall_s(name) - state.get("refund_s", 0.0)  # given back: not start-up
                cache_s = skill_cache_build_s(self.L.skill_cache, state.get("calibration_started_unix", math.inf))
                target, startup = plan_steps(budget_s, calib_wall, step_now, per_step, cache_s)
                state.update(target_steps=target, save_freq=max(1, math.ceil(target / self.s.n_checkpoints)),
                             per_step_s=round(per_step, 4), startup_s=round(startup, 1),
                             skill_cache_build_s=round(cache_s, 1), calibration_wall_s=round(calib_wall, 1))
                save_state()
                self.say(f"[train] {name}: {per_step:.3f}s/step, start-up {startup:.0f}s"
                         + (f" (+ {cache_s:.0f}s skill cache build, once)" if cache_s else "") + f" -> {target} steps")
                continue
            if target is not None and step_now >= target:
                reason = "steps"
            elif fixed is None and remaining <= 0 and (step_now > 0 or restarts > 0):
                reason = "budget"
            else:
                reason = None
            if reason:
                break
            deadline = None if fixed else time.time() + max(remaining, 0)
            if last is None:  # nothing to resume: (re)start from scratch
                shutil.rmtree(out, ignore_errors=True)
                restarts += 1
                first = fixed if fixed else calib
                save_freq = math.ceil(fixed / self.s.n_checkpoints) if fixed else calib
                if fixed:
                    state.update(target_steps=fixed, save_freq=save_freq)
                else:
                    state["calibration_started_unix"] = time.time()  # caches built after it are its one-off cost
                save_state()
                self.say(f"[train] {name}: start ({'fixed ' + str(fixed) if fixed else 'calibration'} steps)")
                log_freq = LOG_FREQ if fixed else 1
                segment([*base, f"--steps={first}", f"--save_freq={save_freq}", f"--log_freq={log_freq}"],
                        "train" if fixed else "calibrate",
                        None if fixed else deadline + 120, 0, log_freq)  # calibration may overrun a tiny budget
                continue
            if not fixed:
                target = self._fit_plan_at_resume(name, state, step_now, remaining, save_state)
            self.say(f"[train] {name}: resume at step {step_now}/{target} ({remaining:.0f}s of budget left)")
            check = None if fixed or replans(state) >= MAX_REPLANS else self._replan_check(
                name, out, state, save_state, budget_now, step_now, time.time())
            save_freq = segment_save_freq(step_now, target, state["save_freq"])
            extra = [s for s in range(step_now + 1, target) if s % save_freq == 0 and s % state["save_freq"]]
            if extra:
                state["extra_checkpoints"] = sorted(set(state.get("extra_checkpoints", []) + extra))
                save_state()
            segment([bin_path("lerobot-train"), "--resume=true", f"--config_path={last / 'train_config.json'}",
                     f"--steps={target}", f"--save_freq={save_freq}", f"--log_freq={LOG_FREQ}"],
                    "train", deadline, step_now, LOG_FREQ, check)
            prune_extra_checkpoints(out, state)
            save_state()

        prune_extra_checkpoints(out, state)
        prune_optimizer_states(out)
        ckpts = checkpoints(out)
        state.update(done=True, finished_by=reason, steps_reached=max(ckpts, default=0),
                     wall_s=round(self.ledger.wall_s(name), 1), budget_s=round(budget_s, 1),
                     checkpoints={str(k): str(v) for k, v in ckpts.items()}, checkpoint_times=ckpt_times)
        save_state()
        given = state.get("refund_s", 0.0)
        self.say(f"[train] {name}: finished by {reason}: {state['steps_reached']} steps in {state['wall_s']:.0f}s"
                 + (f" ({given:.0f}s of it given back: training that cuts lost, in no model)" if given else ""))
        return state

    def _diverged_message(self, name: str, diverged: dict) -> str:
        return (f"{name}: the training loss became non-finite at step {diverged['at_step']} with flags "
                f"{diverged.get('flags') or '(not recorded)'}; the run was stopped there and is not evaluated. "
                f"Train it again from zero with other flags for {name.split('/')[0]}, e.g. a lower learning rate "
                "(--policy-flag POLICY=--policy.optimizer_lr=...): the diverged run is then kept as "
                f"{self.L.run(name)}.diverged-<k> and its time is not charged to the new run.")

    def _set_aside(self, name: str, diverged: dict) -> None:
        """Move a diverged run out of the way (folder, log, ledger records) as `<name>.diverged-<k>`. The ledger
        is renamed first: a kill before the folder moves leaves a run that is set aside again, no record lost."""
        k = 1
        while self.L.run(f"{name}.diverged-{k}").exists():
            k += 1
        aside = f"{name}.diverged-{k}"
        self.ledger.rename_run(name, aside)
        if train_log(self.L, name).is_file():
            train_log(self.L, name).rename(train_log(self.L, aside))
        self.L.run(name).rename(self.L.run(aside))
        self.say(f"[train] {name}: diverged at step {diverged['at_step']} with {diverged.get('flags')}; set aside as "
                 f"{aside}, trained again from zero with the flags given now")

    def _fit_plan_at_resume(self, name, state, step_now, remaining_s, save_state) -> int:
        """The target steps for a segment about to resume at `step_now` with `remaining_s` of budget: a plan
        that the pace measured so far says would overrun the budget is shortened to fit, before the segment
        starts. The correction costs nothing here (the segment pays its start-up either way), while left alone
        the deadline would cut the overrun and lose every step after the last checkpoint. A plan that fits
        is kept: a longer one is the in-segment correction's call, which weighs it against a restart."""
        target, pace = state["target_steps"], state.get("measured_step_s") or state.get("per_step_s")
        fit = fitted_target(step_now, remaining_s - state.get("startup_s", 0.0), pace)
        if fit is not None and step_now < fit < target:  # (a budget too short for even one step: the deadline's)
            state.setdefault("resume_fits", []).append({"at_step": step_now, "from": target, "to": fit})
            state["target_steps"] = fit
            save_state()
            self.say(f"[train] {name}: at {pace:.3f}s/step the plan overruns the budget left: {target} -> {fit} steps")
            target = fit
        return target

    def _replan_check(self, name, out, state, save_state, budget_s, first_step, seg_start):
        """A `stop_when` for a resumed segment: at each of its checkpoints the pace since the previous one
        (the first: since the segment started, less its start-up) gives the steps that fit the budget. Measured
        over at least `MIN_PACE_STRETCH` of the segment, a plan that would not finish within the budget at that
        pace, or one that would end more than `REPLAN_TOLERANCE` short of it by more steps than a restart's
        start-up would cost, stops the segment at that checkpoint; it resumes with the steps that fit (at most
        `MAX_REPLANS` times per run). The calibration's short sample misjudges some runs by 10-40 %, and a run
        cut by its deadline loses the steps after its last checkpoint and never finishes its LR schedule: any
        overrun costs more than a restart, while a short plan only wastes what the correction would gain."""
        startup = state.get("startup_s", 0.0)
        seen = {first_step: seg_start + startup}  # step -> when it was reached
        min_stretch = MIN_PACE_STRETCH * (state["target_steps"] - first_step)

        def check() -> bool:
            newer = sorted(step for step in checkpoints(out) if step > max(seen))
            if not newer or replans(state) >= MAX_REPLANS:
                return False
            now, prev = time.time(), max(seen)
            ckpt = newer[-1]
            if ckpt - prev < min_stretch:  # too short to measure: the next checkpoint measures from `prev`
                return False
            pace = max(1e-6, (now - seen[prev]) / (ckpt - prev))
            seen[ckpt] = now
            left_here = budget_s - self.ledger.wall_s(name) - (now - seg_start)  # if this segment runs on
            target = fitted_target(ckpt, left_here - startup, pace)  # after a restart, which pays the start-up
            planned = state["target_steps"]
            state["measured_step_s"] = round(pace, 4)
            overruns = (planned - ckpt) * pace > left_here
            # Lengthening pays the start-up again: a correction worth less training than that is not made.
            gain = target - planned
            stop = overruns or (gain > REPLAN_TOLERANCE * planned and gain * pace > startup)
            if stop:
                state.update(target_steps=target, planned_steps=planned, replans=replans(state) + 1,
                             save_freq=max(1, math.ceil(target / self.s.n_checkpoints)))
                self.say(f"[train] {name}: measured {pace:.3f}s/step at step {ckpt}: {planned} -> {target} steps")
            save_state()
            return stop
        return check

    def _cut_tail(self, name: str, state: dict, ckpt_times: dict, step_now: int) -> tuple[float, int, str]:
        """(seconds, segment index, "deadline" | "interrupted"): the training that the run's last segment did
        after its last checkpoint (`step_now`), when that segment was cut (by its deadline, or by the study's
        end) and no refund was given for it yet; (0, -1, "") otherwise. Deadline cuts are given back once per
        run; a checkpoint whose time was not recorded (the study died first) gives nothing back. A run with no
        checkpoint yet whose segment the study's end cut gets that whole segment back: the run starts again
        from zero, so none of it is in any model."""
        records = self.ledger.budget_segments(name)
        if records and step_now == 0 and not ckpt_times:
            rec, seg = records[-1], len(records) - 1
            if rec.get("interrupted") and seg not in state.get("refunded_segments", []) and rec["wall_s"] > 0:
                return rec["wall_s"], seg, "interrupted"
            return 0.0, -1, ""
        if (not records or str(step_now) not in ckpt_times or max(map(int, ckpt_times)) != step_now
                or len(records) - 1 in state.get("refunded_segments", [])):
            return 0.0, -1, ""
        rec = records[-1]
        kind = "deadline" if rec.get("stopped_at_deadline") else "interrupted" if rec.get("interrupted") else ""
        if not kind or (kind == "deadline" and state.get("deadline_refunds", 0) >= 1):
            return 0.0, -1, ""
        # since the last checkpoint, but no further back than this segment's start (earlier ones were settled)
        cut = min(self.ledger.wall_s(name) - ckpt_times[str(step_now)], rec["wall_s"])
        pace = checkpoint_pace(ckpt_times) or state.get("per_step_s") or 0.0
        return (cut, len(records) - 1, kind) if cut > pace else (0.0, -1, "")

    def _refund_cut_tail(self, name, state, ckpt_times, step_now, budget_s, save_state) -> None:
        """Give back the budget time a cut segment spent after its last checkpoint (that training is in no
        model). After a deadline cut the plan was too long for the budget: the steps are planned again."""
        cut, seg, kind = self._cut_tail(name, state, ckpt_times, step_now)
        if not cut:
            return
        state["refund_s"] = round(state.get("refund_s", 0.0) + cut, 1)
        state.setdefault("refunded_segments", []).append(seg)
        where = f"after step {step_now}'s checkpoint" if step_now else "before the run's first checkpoint (it starts again)"
        msg = f"[train] {name}: a cut ({kind}) lost {cut:.0f}s of training {where}; given back"
        if kind == "deadline" and state.get("target_steps"):
            state["deadline_refunds"] = state.get("deadline_refunds", 0) + 1
            pace = checkpoint_pace(ckpt_times) or state.get("measured_step_s") or state["per_step_s"]
            left = budget_s + state["refund_s"] - self.ledger.wall_s(name) - state.get("startup_s", 0.0)
            state.update(target_steps=fitted_target(step_now, left, pace), cut_at_step=step_now)
            msg += f": {state['target_steps'] - step_now} more steps at {pace:.2f}s/step"
        save_state()
        self.say(msg)

    # ----------------------------------------------------------------------------------------- policies
    def train_policy(self, policy: str) -> dict:
        budget = self.s.train_minutes * 60
        flags = train_flags(policy, self.s, self.L)
        if base_policy(policy) != "hiervla":
            return {"runs": {"train": self.run(policy, flags, budget)}}
        stage1 = run_names(policy)[0]
        shared = policy in SHARED_STAGE1
        s2_steps = self._hiervla_stage2_steps(policy) if shared else None
        s1_flags = train_flags("hiervla", self.s, self.L) if shared else flags
        s1 = self.run(stage1, [*s1_flags, *hiervla_stage_flags("skill", None, self.L)], budget * HIERVLA_STAGE1_SHARE)
        skill = last_checkpoint(self.L.run(stage1) / "train")
        # stage 1's given-back time is not stage 2's to pay: only its training time counts against the budget
        s2_budget = budget - (self.ledger.wall_s(stage1) - s1.get("refund_s", 0.0))
        s2 = self.run(f"{policy}/stage2", [*flags, *hiervla_stage_flags("control", skill, self.L)], s2_budget,
                      steps=s2_steps)
        return {"runs": {"stage1": s1, "stage2": s2}}

    def _hiervla_stage2_steps(self, policy: str) -> int:
        """The steps HierVLA's finished stage 2 reached: a low-level ablation trains exactly as many, so the
        change it makes is the only difference (a wall-clock budget would buy it other step counts wherever the
        pace differs: another machine, other guests on the host, a slower low level)."""
        path = self.L.run("hiervla/stage2") / "state.json"
        state = json.loads(path.read_text()) if path.exists() else {}
        if not state.get("done"):
            raise RuntimeError(f"{policy} trains stage 2 for as many steps as HierVLA's stage 2 reached, and HierVLA's "
                               f"stage 2 has not finished in {self.L.root}: train hiervla first (`--steps train "
                               f"--policies hiervla {policy}` trains both, in that order)")
        return int(state["steps_reached"])


def training_order(policies: list[str]) -> list[str]:
    """`policies` in the order they train: a low-level ablation after the rest, as it trains as many stage-2 steps
    as HierVLA's finished stage 2."""
    return sorted(policies, key=lambda p: p in SHARED_STAGE1)


def final_run_dir(layout: Layout, policy: str) -> Path:
    sub = "stage2" if base_policy(policy) == "hiervla" else ""
    return (layout.run(policy) / sub / "train") if sub else layout.run(policy) / "train"


def run_names(policy: str) -> list[str]:
    """The training runs of `policy`, in order (HierVLA's two stages, the first possibly HierVLA's own; one run
    for the others)."""
    if base_policy(policy) != "hiervla":
        return [policy]
    return ["hiervla/stage1" if policy in SHARED_STAGE1 else f"{policy}/stage1", f"{policy}/stage2"]


def training_summary(layout: Layout, ledger: Ledger, policy: str) -> dict:
    """Steps reached and wall seconds per run of `policy` (from the run states and the ledger)."""
    out = {}
    for n in run_names(policy):
        sp = layout.run(n) / "state.json"
        st = json.loads(sp.read_text()) if sp.exists() else {}
        out[n] = {"done": bool(st.get("done")), "steps": st.get("steps_reached"), "target_steps": st.get("target_steps"),
                  "wall_s": round(ledger.wall_s(n), 1), "finished_by": st.get("finished_by"),
                  "per_step_s": st.get("per_step_s"), "segments": len(ledger.records(n)),
                  "refund_s": st.get("refund_s", 0.0),
                  # a wall-clock budgeted run calibrates its step time first; a fixed-step run never does
                  "budgeted": st.get("per_step_s") is not None,
                  "cpu_steal": mean_steal(ledger.budget_segments(n))}
    return out
