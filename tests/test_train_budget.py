"""The study's training budget without training: `hiervla-study --steps train` turns minutes into steps
(calibration, plan, corrections at checkpoints, refunds of cut training) through `Trainer` with `lerobot-train`
replaced by fakes that take simulated time. The real trainer is driven in tests/test_study.py."""

from __future__ import annotations

import json

import pytest

def test_the_plan_fits_the_budget_and_pays_the_skill_cache_build_once(tmp_path):
    import json

    from lerobot_hiervla.skill_cache import build_record_path
    from lerobot_hiervla.study.train import plan_steps, skill_cache_build_s, step_seconds

    log = tmp_path / "train.log"
    old = "\n$ lerobot-train (an earlier attempt)\n" + "step:1 updt_s:9.000 data_s:1.000\n" * 40
    steps = "".join(f"step:{i} updt_s:{0.9 if i <= 15 else 0.5:.3f} data_s:0.020\n" for i in range(1, 41))
    log.write_text(old + "\n$ lerobot-train --steps=40\n" + steps)
    assert step_seconds(log) == pytest.approx(0.52)  # newest segment only, its warm-up steps left out
    # Two caches in the study's cache folder: one built by an earlier run, one by this calibration (from t=1000).
    caches = tmp_path / "skill_cache"
    caches.mkdir()
    for name, build_s, finished in (("earlier", 300.0, 900.0), ("this_run", 600.0, 1650.0)):
        (caches / f"{name}.safetensors").write_bytes(b"")
        build_record_path(caches / f"{name}.safetensors").write_text(
            json.dumps({"frames": 30000, "processes": 1, "build_s": build_s, "finished_unix": finished}))
    assert skill_cache_build_s(caches, since_unix=1000.0) == pytest.approx(600.0)
    assert skill_cache_build_s(caches, since_unix=2000.0) == 0.0  # a later segment read the cache back
    # 1600 s budget; calibration: 40 steps (20.8 s), 600 s of cache build and 30 s of start-up
    target, startup = plan_steps(1600.0, 650.8, 40, 0.52, one_off_s=600.0)
    assert startup == pytest.approx(30.0)  # the resumed segment pays the start-up again, not the cache build
    assert target == 40 + int((1600.0 - 650.8 - 30.0) / 0.52 * 0.95)
    # Without a cache build the whole non-step time is start-up.
    assert plan_steps(1600.0, 50.8, 40, 0.52) == (40 + int((1600.0 - 50.8 - 30.0) / 0.52 * 0.95), pytest.approx(30.0))


def _checkpoint(out, step):  # laid out as lerobot-train writes one
    d = out / "checkpoints" / f"{step:06d}"
    (d / "pretrained_model").mkdir(parents=True)
    (d / "training_state").mkdir()
    (d / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    last = out / "checkpoints" / "last"
    last.unlink(missing_ok=True)
    last.symlink_to(d.name)


def simulated_lerobot_train(out, clock, before=None, loss=lambda step: 0.5, steal=None):
    """A fake `run_logged(lerobot-train ...)` that takes simulated time: 30 s of start-up, then 0.5 s per step
    from the newest checkpoint in `out` to `--steps` (every `--log_freq` steps a line with `loss(step)`, printed
    as lerobot-train prints it; `stop_when` is asked every
    10 steps, as `run_logged` asks it after each heartbeat), then a checkpoint there. `before(record, heartbeat)`
    runs first and returns extra seconds the segment spent (a cache build), or raises (the study was stopped).
    `steal(record)` gives the segment's CPU steal share, as `run_logged` measures it (none by default)."""
    from lerobot_hiervla.study import train as train_mod

    from lerobot.utils.utils import format_big_number

    def fake(cmd, log, env, ledger, record, heartbeat, deadline=None, progress=None, stop_when=None, **_):
        log.parent.mkdir(parents=True, exist_ok=True)
        extra = before(record, heartbeat) if before else 0.0
        steps = int(next(a for a in cmd if a.startswith("--steps=")).split("=")[1])
        log_freq = int(next(a for a in cmd if a.startswith("--log_freq=")).split("=")[1])
        start_step = step = max(train_mod.checkpoints(out), default=0)
        early = False
        with open(log, "a", buffering=1) as f:
            f.write(f"\n$ {' '.join(map(str, cmd))}\n")
            while step < steps and not early:
                step += 1
                if step % log_freq == 0:  # as lerobot-train prints it: step:1K from step 1000 on
                    f.write(f"step:{format_big_number(step)} smpl:{format_big_number(16 * step)} "
                            f"loss:{loss(step):.3f} updt_s:0.480 data_s:0.020\n")
                early = stop_when is not None and step % 10 == 0 and stop_when()
        wall = extra + 30.0 + (step - start_step) * 0.5
        clock[0] += wall - extra
        if not early:
            _checkpoint(out, steps)
            (out / "checkpoints" / "last" / "pretrained_model" / "train_config.json").write_text("{}")
        progress()
        rec = {**record, "wall_s": wall, "returncode": -15 if early else 0, "stopped_at_deadline": False,
               "stopped_early": early}
        if steal:
            rec["cpu_steal"] = steal(record)
        ledger.add(**rec)
        return rec
    return fake


def test_a_calibration_that_builds_the_skill_cache_is_charged_the_build_once(tmp_path, monkeypatch):
    """A whole run through the Trainer, lerobot-train replaced by a fake that takes simulated time: the
    calibration builds a skill cache (500 s) beside a cache another run built earlier (not its cost)."""
    from lerobot_hiervla.skill_cache import build_record_path
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import CALIB_STEPS, Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    layout = Layout(tmp_path / "wd")
    layout.skill_cache.mkdir(parents=True)
    out = layout.run("r") / "train"

    def write_cache(name, build_s):  # a cache file and its build record, finished now
        (layout.skill_cache / f"{name}.safetensors").write_bytes(b"")
        build_record_path(layout.skill_cache / f"{name}.safetensors").write_text(json.dumps(
            {"frames": 100, "processes": 1, "build_s": build_s, "finished_unix": clock[0]}))

    write_cache("another_run", 300.0)
    clock[0] += 10.0

    def calibration_builds_a_cache(record, heartbeat):
        if record["kind"] != "calibrate":
            return 0.0
        clock[0] += 500.0
        write_cache("this_run", 500.0)
        return 500.0

    monkeypatch.setattr(train_mod, "run_logged", simulated_lerobot_train(out, clock, calibration_builds_a_cache))
    trainer = Trainer(Settings(), layout, Ledger(tmp_path / "ledger.jsonl"), say=lambda msg: None)
    state = trainer.run("r", [], 2000.0)
    calib_wall = 30.0 + CALIB_STEPS * 0.5 + 500.0
    assert state["skill_cache_build_s"] == 500.0 and state["startup_s"] == pytest.approx(30.0)
    assert state["target_steps"] == CALIB_STEPS + int((2000.0 - calib_wall - 30.0) / 0.5 * 0.95)
    assert state["done"] and state["finished_by"] == "steps" and state["steps_reached"] == state["target_steps"]


def test_a_misjudged_plan_is_corrected_at_a_checkpoint(tmp_path, monkeypatch):
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import MAX_REPLANS, Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    out = tmp_path / "train"
    _checkpoint(out, 40)  # the calibration's
    ledger = Ledger(tmp_path / "ledger.jsonl")
    ledger.add(run="r", kind="calibrate", wall_s=60.0)
    trainer = Trainer(Settings(), Layout(tmp_path / "wd"), ledger, say=lambda msg: None)
    state, saved = {"target_steps": 1000, "save_freq": 200, "startup_s": 20.0}, []
    check = trainer._replan_check("r", out, state, lambda: saved.append(dict(state)), 1000.0, 40, clock[0])
    clock[0] += 270.0  # 20 s of start-up, then 200 steps at 1.25 s each (the plan assumed less)
    assert check() is False and not saved  # no checkpoint of this segment yet
    _checkpoint(out, 240)
    assert check() is True  # stop at this checkpoint and resume with the steps that fit
    # 1000 s budget - 60 s calibration - 270 s so far - 20 s start-up of the next segment = 650 s at 1.25 s/step
    assert state["target_steps"] == 240 + int(650 / 1.25 * 0.95) == 734 and state["planned_steps"] == 1000
    assert state["measured_step_s"] == pytest.approx(1.25) and saved[-1]["replans"] == 1
    assert state["save_freq"] == -(-734 // 5) == 147

    # The resumed segment: on plan at a checkpoint, then slower; the pace is the one since the last one.
    ledger.add(run="r", kind="train", wall_s=270.0)
    check = trainer._replan_check("r", out, state, lambda: saved.append(dict(state)), 1000.0, 240, clock[0])
    clock[0] += 20.0 + 201 * 1.25
    _checkpoint(out, 441)
    assert check() is False and state["target_steps"] == 734  # 728 would fit: within the 10 % tolerance
    clock[0] += 147 * 2.0
    _checkpoint(out, 588)  # 2 s/step since step 441: 1000 - 330 - 565.25 - 20 = 84.75 s left
    assert check() is True and state["target_steps"] == 588 + int(84.75 / 2.0 * 0.95) == 628 and state["replans"] == 2
    state["replans"] = MAX_REPLANS  # each correction pays a start-up: a bounded number per run
    check = trainer._replan_check("r", out, state, lambda: None, 1000.0, 588, clock[0])
    clock[0] += 100.0
    _checkpoint(out, 600)
    assert check() is False and state["target_steps"] == 628


def test_no_correction_from_a_short_stretch_or_worth_less_than_a_restart(tmp_path, monkeypatch):
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    trainer = Trainer(Settings(), Layout(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl"), say=lambda msg: None)
    # A regular checkpoint 24 steps after a restart (406 -> 430 of a 665-step segment) times the start-up's
    # first steps; the pace is measured from the segment's start at the next checkpoint instead.
    out, state = tmp_path / "a", {"target_steps": 1071, "save_freq": 215, "startup_s": 30.0}
    _checkpoint(out, 406)
    check = trainer._replan_check("r", out, state, lambda: None, 700.0, 406, clock[0])
    clock[0] += 30.0 + 24 * 0.45
    _checkpoint(out, 430)
    assert check() is False and "measured_step_s" not in state and state["target_steps"] == 1071
    clock[0] += 215 * 0.6
    _checkpoint(out, 645)
    assert check() is True and state["measured_step_s"] == pytest.approx((24 * 0.45 + 215 * 0.6) / 239, abs=1e-4)

    # 10.5 % off (1000 -> 1105 steps) but only 52.5 s of training at 0.5 s/step, less than a restart's 56 s.
    out, state = tmp_path / "b", {"target_steps": 1000, "save_freq": 200, "startup_s": 56.0}
    _checkpoint(out, 500)
    check = trainer._replan_check("r", out, state, lambda: None, 428.0, 500, clock[0])
    clock[0] += 56.0 + 100 * 0.5
    _checkpoint(out, 600)
    assert check() is False and state["target_steps"] == 1000 and state["measured_step_s"] == pytest.approx(0.5)


def test_a_plan_that_overruns_by_less_than_the_tolerance_is_still_shortened(tmp_path, monkeypatch):
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import REPLAN_TOLERANCE, Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    ledger = Ledger(tmp_path / "ledger.jsonl")
    ledger.add(run="r", kind="calibrate", wall_s=60.0)
    trainer = Trainer(Settings(), Layout(tmp_path / "wd"), ledger, say=lambda msg: None)
    for pace, overruns in ((0.98, True), (0.94, False)):
        out, state = tmp_path / f"p{pace}", {"target_steps": 1000, "save_freq": 200, "startup_s": 20.0}
        _checkpoint(out, 40)
        check = trainer._replan_check("r", out, state, lambda: None, 1000.0, 40, clock[0])
        clock[0] += 20.0 + 200 * pace
        _checkpoint(out, 240)
        left = 1000.0 - 60.0 - (20.0 + 200 * pace)  # what this segment has left if it runs on
        fit = 240 + int((left - 20.0) / pace * 0.95)
        assert abs(fit - 1000) < REPLAN_TOLERANCE * 1000  # a small misjudgement either way
        assert ((1000 - 240) * pace > left) is overruns
        # 0.98 s/step: 760 steps need 745 s of the 724 s left; the deadline would cut them and lose every step
        # since the last checkpoint, so the plan is shortened at once. 0.94 s/step: they fit, no restart.
        assert check() is overruns
        assert state["target_steps"] == (fit if overruns else 1000), (pace, state)


def test_training_a_cut_lost_after_its_last_checkpoint_is_given_back(tmp_path):
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import Trainer

    ledger = Ledger(tmp_path / "ledger.jsonl")
    ledger.add(run="r", kind="calibrate", wall_s=60.0)
    ledger.add(run="r", kind="train", wall_s=1000.0, stopped_at_deadline=True)  # 1060 s spent of 1000
    trainer = Trainer(Settings(), Layout(tmp_path / "wd"), ledger, say=lambda msg: None)
    times = {"40": 60.0, "140": 460.0, "240": 860.0}  # 4 s/step; the last checkpoint 200 s before the cut
    state, saved = {"target_steps": 300, "per_step_s": 3.0, "startup_s": 20.0}, []
    assert trainer._cut_tail("r", state, times, 240) == (pytest.approx(200.0), 1, "deadline")
    assert trainer._cut_tail("r", state, times, 260)[0] == 0.0  # a checkpoint of unknown time: nothing
    trainer._refund_cut_tail("r", state, times, 240, 1000.0, lambda: saved.append(dict(state)))
    # 1000 + 200 - 1060 - 20 s start-up = 120 s at the measured 4 s/step
    assert state["refund_s"] == 200.0 and state["target_steps"] == 240 + int(120 / 4.0 * 0.95) and saved
    trainer._refund_cut_tail("r", state, times, 240, 1000.0, lambda: None)
    assert state["refund_s"] == 200.0  # a segment is given back once
    ledger.add(run="r", kind="train", wall_s=150.0, stopped_at_deadline=True)
    assert trainer._cut_tail("r", state, times, 240)[0] == 0.0  # and a deadline cut once per run
    ledger.add(run="r", kind="train", wall_s=150.0, interrupted=True)  # the study itself was stopped
    times["268"] = 1300.0  # 1360 s spent: 60 s after this checkpoint
    assert trainer._cut_tail("r", state, times, 268) == (pytest.approx(60.0), 3, "interrupted")
    trainer._refund_cut_tail("r", state, times, 268, 1000.0, lambda: None)
    assert state["refund_s"] == 260.0 and state["target_steps"] == 268  # not replanned after an interruption
    ledger.add(run="r", kind="train", wall_s=2.0, interrupted=True)
    assert trainer._cut_tail("r", state, times, 268)[0] == 0.0  # under a step's time: nothing to give back


def test_a_plan_that_would_overrun_the_budget_is_shortened_before_its_segment_resumes(tmp_path):
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import Trainer

    trainer = Trainer(Settings(), Layout(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl"), say=lambda msg: None)
    state, saved = {"target_steps": 1000, "per_step_s": 0.4, "measured_step_s": 0.5, "startup_s": 20.0}, []
    # 250 s left - 20 s start-up = 230 s at the measured 0.5 s/step (not the calibration's 0.4): 437 steps
    assert trainer._fit_plan_at_resume("r", state, 500, 250.0, lambda: saved.append(dict(state))) == 937
    assert state["target_steps"] == 937 and saved[-1]["resume_fits"] == [{"at_step": 500, "from": 1000, "to": 937}]
    # a plan that fits is kept, even one that ends early (lengthening it is the in-segment correction's call)
    assert trainer._fit_plan_at_resume("r", state, 500, 600.0, lambda: saved.append(0)) == 937 and len(saved) == 1
    state = {"target_steps": 1000, "per_step_s": 0.5, "startup_s": 20.0}  # calibrated, not measured since
    assert trainer._fit_plan_at_resume("r", state, 500, 250.0, lambda: None) == 500 + int(230 / 0.5 * 0.95)
    state = {"target_steps": 1000, "per_step_s": 0.5, "startup_s": 20.0}
    assert trainer._fit_plan_at_resume("r", state, 500, 20.2, lambda: None) == 1000  # no step fits: the deadline's
    assert "resume_fits" not in state


def test_a_checkpoint_cut_short_by_a_kill_is_not_resumed_from(tmp_path):
    from lerobot_hiervla.study.run_checkpoints import checkpoints, last_checkpoint, prune_optimizer_states

    out = tmp_path / "train"
    for step in (2, 4):
        d = out / "checkpoints" / f"{step:06d}"
        (d / "pretrained_model").mkdir(parents=True)
        (d / "pretrained_model" / "train_config.json").write_text("{}")
        (d / "training_state").mkdir()
        (d / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    assert checkpoints(out) == {} and last_checkpoint(out) is None  # no `last` link yet: none complete
    (out / "checkpoints" / "last").symlink_to("000002")  # step 4 was being written when killed
    assert list(checkpoints(out)) == [2]
    assert last_checkpoint(out) == out / "checkpoints" / "last" / "pretrained_model"
    for step in (1, 2):  # an older complete checkpoint loses its optimizer state, the newest keeps it
        d = out / "checkpoints" / f"{step:06d}" / "training_state"
        d.mkdir(parents=True, exist_ok=True)
        (d / "optimizer_state.safetensors").write_text("x")
        (d / "training_step.json").write_text(json.dumps({"step": step}))
        (d.parent / "pretrained_model").mkdir(exist_ok=True)
    prune_optimizer_states(out)
    assert not (out / "checkpoints" / "000001" / "training_state" / "optimizer_state.safetensors").exists()
    assert (out / "checkpoints" / "000002" / "training_state" / "optimizer_state.safetensors").exists()


def test_a_short_segment_checkpoints_early_and_its_extra_checkpoints_go(tmp_path):
    from lerobot_hiervla.study.run_checkpoints import checkpoints, prune_extra_checkpoints
    from lerobot_hiervla.study.train import segment_save_freq

    assert segment_save_freq(40, 1000, 200) == 200  # the next regular checkpoint (200) is early enough
    # A top-up from 189 to 243 with the run's save_freq 63 would have no checkpoint before its last step,
    # so a deadline could cut all of it. It saves every 17 steps instead: at 204 (15 steps in, past the
    # start-up's slow steps), 221, 238 and 243.
    assert segment_save_freq(189, 243, 63) == 17
    assert segment_save_freq(640, 642, 151) == 151  # 2 steps: nothing to split
    out = tmp_path / "train"
    for step in (189, 198, 216):
        _checkpoint(out, step)
    state = {"extra_checkpoints": [198, 216, 234]}
    prune_extra_checkpoints(out, state)  # 216 is the newest (the resume point): kept, like 234 to come
    assert sorted(checkpoints(out)) == [189, 216] and state["extra_checkpoints"] == [216, 234]
    _checkpoint(out, 243)
    prune_extra_checkpoints(out, state)
    assert sorted(checkpoints(out)) == [189, 243] and state["extra_checkpoints"] == []  # 234 never came


def test_a_calibration_cut_before_the_first_checkpoint_is_given_back_whole(tmp_path, monkeypatch):
    """The study is stopped 200 s into a run's calibration, before its first checkpoint: the rerun starts the
    run from zero, gives those 200 s back, and plans the same steps as a run that was never cut."""
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import CALIB_STEPS, Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    layout = Layout(tmp_path / "wd")
    out = layout.run("r") / "train"
    calls = []

    def stopped_in_the_first_calibration(record, heartbeat):
        calls.append(record["kind"])
        if len(calls) == 1:  # the study is killed mid-calibration: its heartbeat is all that is left
            out.mkdir(parents=True)
            (out / "partial").write_text("")  # what the killed trainer left: no checkpoint
            heartbeat.write_text(json.dumps({"record": record, "start": clock[0], "last": clock[0] + 200.0,
                                             "pid": 1, "step": 0}))
            clock[0] += 200.0
            raise KeyboardInterrupt("the study was stopped")
        return 0.0

    monkeypatch.setattr(train_mod, "run_logged", simulated_lerobot_train(out, clock, stopped_in_the_first_calibration))
    ledger, said = Ledger(tmp_path / "ledger.jsonl"), []
    with pytest.raises(KeyboardInterrupt):
        Trainer(Settings(), layout, ledger, say=said.append).run("r", [], 2000.0)
    state = Trainer(Settings(), layout, ledger, say=said.append).run("r", [], 2000.0)
    assert calls == ["calibrate", "calibrate", "train"] and not (out / "partial").exists()  # from zero
    assert ledger.records("r")[0]["interrupted"] and ledger.records("r")[0]["wall_s"] == 200.0
    assert state["refund_s"] == 200.0 and state["refunded_segments"] == [0]
    assert "[train] r: a cut (interrupted) lost 200s of training before the run's first checkpoint (it starts again); " \
           "given back" in said
    calib_wall = 30.0 + CALIB_STEPS * 0.5
    assert state["calibration_wall_s"] == calib_wall and state["startup_s"] == pytest.approx(30.0)
    assert state["target_steps"] == CALIB_STEPS + int((2000.0 - calib_wall - 30.0) / 0.5 * 0.95)  # as if uncut
    assert state["done"] and state["finished_by"] == "steps" and state["steps_reached"] == state["target_steps"]
    assert state["wall_s"] == pytest.approx(200.0 + calib_wall + 30.0 + (state["target_steps"] - CALIB_STEPS) * 0.5)


def test_the_nan_watch_reads_only_what_the_log_appends_and_steps_print_as_lerobot_prints_them(tmp_path):
    from lerobot.utils.utils import format_big_number
    from lerobot_hiervla.study.divergence import NonFiniteWatch, first_non_finite, logged_step, printed_step

    log = tmp_path / "train.log"
    log.write_text("\n$ lerobot-train --policy.optimizer_lr=3e-3\nstep:10 loss:nan\n")  # before the watch: not its
    watch = NonFiniteWatch(log)
    assert not watch()
    with log.open("a") as f:
        f.write("\n$ lerobot-train --resume=true\nstep:1K smpl:16K flow_loss:nan loss:0.500\nstep:1K loss:na")
    assert not watch() and watch.offset == log.stat().st_size  # a sub-loss is not the loss; a half line waits
    with log.open("a") as f:
        f.write("n grdn:1.0\n")
    assert watch() and watch.index == 1 and watch.offset == log.stat().st_size
    assert logged_step(1005, 10, watch.index) == 1020  # resumed at 1005: its losses are those of 1010, 1020, ...
    assert [printed_step(f"step:{format_big_number(n)} smpl:1") for n in (740, 1230, 2600)] == [740, 1000, 3000]
    assert first_non_finite(log) == (10, ["--policy.optimizer_lr=3e-3"])


@pytest.mark.parametrize("nan_from", [100, 1225])
def test_a_run_whose_loss_goes_nan_is_stopped_and_trained_again_only_with_other_flags(tmp_path, monkeypatch, nan_from):
    """The loss goes nan at step `nan_from` under lr 3e-3: the run stops there (not at its last step) and says
    so, with the exact step (LeRobot's log shows `step:1K` at 1225); a rerun with the same flags refuses to
    train; one with a lower learning rate sets the diverged run aside (folder, log, ledger records) and trains
    from zero on a budget that does not pay for the diverged one."""
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.cli import SettingsConflict, check_and_store_settings, settings_from_args
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.divergence import TrainingDiverged, diverged_runs, divergence, train_log
    from lerobot_hiervla.study.report import write_report
    from lerobot_hiervla.study.train import Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    layout, ledger = Layout(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl")
    out, fast, slow = layout.run("act") / "train", ["--policy.optimizer_lr=3e-3"], ["--policy.optimizer_lr=1e-3"]
    monkeypatch.setattr(train_mod, "run_logged", simulated_lerobot_train(
        out, clock, loss=lambda step: float("nan") if step >= nan_from else 0.5))
    check_and_store_settings(settings_from_args(["--policy-flag", f"act={fast[0]}"])[0], layout)
    with pytest.raises(TrainingDiverged, match=rf"act: the training loss became non-finite at step {nan_from} with flags "
                                               r"\['--policy.optimizer_lr=3e-3'\]"):
        Trainer(Settings(), layout, ledger, say=lambda m: None).run("act", fast, 2000.0)
    state = json.loads((layout.run("act") / "state.json").read_text())
    assert state["diverged"] == {"at_step": nan_from, "flags": fast, "last_checkpoint": 40} and not state.get("done")
    assert ledger.records("act")[-1]["stopped_early"]  # stopped at the nan, not trained on to its planned end
    assert divergence(layout, "act")["at_step"] == nan_from
    spent = ledger.wall_s("act")
    with pytest.raises(TrainingDiverged):  # the same flags again: nothing trains
        Trainer(Settings(), layout, ledger, say=lambda m: None).run("act", fast, 2000.0)
    assert ledger.wall_s("act") == spent

    layout.runs.mkdir(exist_ok=True)
    (layout.run("hiervla")).mkdir()  # a policy that did not diverge keeps its flags frozen
    with pytest.raises(SettingsConflict, match="hiervla"):
        check_and_store_settings(settings_from_args(["--policy-flag", f"act={slow[0]}",
                                                     "--policy-flag", "hiervla=--policy.control_stage_lr=1"])[0], layout)
    check_and_store_settings(settings_from_args(["--policy-flag", f"act={slow[0]}"])[0], layout)  # diverged: allowed
    said = []
    monkeypatch.setattr(train_mod, "run_logged", simulated_lerobot_train(out, clock))
    state = Trainer(Settings(), layout, ledger, say=said.append).run("act", slow, 2000.0)
    assert state["done"] and state["flags"] == slow and state["steps_reached"] == state["target_steps"]
    assert state["wall_s"] <= 2000.0 * 1.05 and state["target_steps"] > 2000  # its own full budget
    assert ledger.wall_s("act.diverged-1") == spent and ledger.wall_s("act") == state["wall_s"]
    assert (layout.run("act.diverged-1") / "state.json").is_file() and train_log(layout, "act.diverged-1").is_file()
    assert any("set aside as act.diverged-1" in m for m in said)
    [aside] = diverged_runs(layout, "act")
    assert aside["run"] == "act.diverged-1" and aside["at_step"] == nan_from and aside["changed_flags"] == fast
    replacement = layout.run("act") / "state.json"
    kept = replacement.read_text()
    replacement.unlink()  # as between the set-aside and the new run's first state: which flags changed is unknown
    assert diverged_runs(layout, "act")[0]["changed_flags"] is None
    (layout.data / "meta").mkdir(parents=True)
    (layout.data / "meta" / "hiervla_demos.json").write_text(json.dumps({"episodes": [
        {"episode_index": 0, "task_id": 0, "init_state_index": 10, "length": 100}]}))
    write_report(Settings(policies=["act"], task_ids=[0]), layout, ledger, tmp_path / "early")
    assert (f"- act.diverged-1: the training loss became non-finite at step {nan_from} with --policy.optimizer_lr=3e-3; "
            "set aside and to be trained again from zero with other flags (that run has not started yet)"
            ) in (tmp_path / "early" / "README.md").read_text()
    replacement.write_text(kept)

    res = write_report(Settings(policies=["act"], task_ids=[0]), layout, ledger, tmp_path / "results")
    assert res["policies"]["act"]["diverged_runs"][0]["wall_s"] == spent
    assert (f"- act.diverged-1: the training loss became non-finite at step {nan_from} with --policy.optimizer_lr=3e-3; "
            "set aside and trained again from zero with the flags under 'Changes from each policy's defaults' "
            f"(its {spent:.0f} s are not charged to the new run).") in (tmp_path / "results" / "README.md").read_text()


def test_a_low_level_ablation_trains_stage_2_from_hiervlas_own_stage_1(tmp_path, monkeypatch):
    """hiervla_nowp changes only the low level: its stage 2 starts from HierVLA's stage-1 checkpoint (trained once,
    with HierVLA's flags) and trains exactly the steps HierVLA's finished stage 2 reached, whatever the wall clock;
    before HierVLA's stage 2 has finished it is refused. An ablation of the skill space trains its own stages."""
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import Trainer, run_names, training_order, training_summary

    layout = Layout(tmp_path / "wd")
    ledger = Ledger(tmp_path / "ledger.jsonl")
    calls = []

    def fake_run(self, name, flags, budget_s, steps=None):
        done = ledger.records(name)
        calls.append((name, flags, budget_s, bool(done), steps))
        if not done:  # trains: 90 % of its budget, one checkpoint
            _checkpoint(layout.run(name) / "train", 100)
            (layout.run(name) / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json").write_text("{}")
            ledger.add(run=name, kind="train", wall_s=0.9 * budget_s)
            reached = steps if steps is not None else 1234 + len(calls)  # budget-planned: some count of its own
            (layout.run(name) / "state.json").write_text(json.dumps({"done": True, "steps_reached": reached}))
        return json.loads((layout.run(name) / "state.json").read_text())

    monkeypatch.setattr(Trainer, "run", fake_run)
    s = Settings(train_minutes=60, policy_flags={"hiervla": ["--policy.skill_stage_lr=1e-3"],
                                                 "hiervla_nowp": ["--policy.control_stage_lr=1e-4"]})
    trainer = Trainer(s, layout, ledger, say=lambda msg: None)
    with pytest.raises(RuntimeError, match="train hiervla first"):
        trainer.train_policy("hiervla_nowp")
    assert calls == []  # refused before anything trained
    assert training_order(["hiervla_nowp", "act", "hiervla"]) == ["act", "hiervla", "hiervla_nowp"]
    trainer.train_policy("hiervla")
    trainer.train_policy("hiervla_nowp")
    trainer.train_policy("hiervla_snn0")
    names = [c[0] for c in calls]
    assert names == ["hiervla/stage1", "hiervla/stage2", "hiervla/stage1", "hiervla_nowp/stage2",
                     "hiervla_snn0/stage1", "hiervla_snn0/stage2"]
    (_, hv_flags, s1_budget, _, _), hv_s2, (_, again_flags, _, reused, _), nowp_s2, (_, snn_flags, *_), snn_s2 = calls
    assert reused and again_flags == hv_flags  # the same run with the same flags: skipped, not retrained
    assert "--policy.low_level_conditioning=skill" not in hv_flags and "--policy.control_stage_lr=1e-4" not in hv_flags
    assert "--policy.snn_loss_weight=0" in snn_flags
    checkpoint = f"--policy.skill_checkpoint={layout.run('hiervla/stage1') / 'train/checkpoints/last/pretrained_model'}"
    assert checkpoint in nowp_s2[1] and "--policy.low_level_conditioning=skill" in nowp_s2[1]
    assert "--policy.control_stage_lr=1e-4" in nowp_s2[1]
    hv_steps = json.loads((layout.run("hiervla/stage2") / "state.json").read_text())["steps_reached"]
    assert hv_s2[4] is None and snn_s2[4] is None  # HierVLA and the skill-space ablation: wall-clock budgets
    assert nowp_s2[4] == hv_steps  # the ablation: HierVLA's stage-2 step count
    assert run_names("hiervla_nowp") == ["hiervla/stage1", "hiervla_nowp/stage2"]
    assert list(training_summary(layout, ledger, "hiervla_nowp")) == ["hiervla/stage1", "hiervla_nowp/stage2"]


def test_a_run_given_a_step_count_trains_exactly_that_without_calibrating(tmp_path, monkeypatch):
    """`Trainer.run(..., steps=N)` (a low-level ablation's stage 2) skips calibration and the budget plan and
    trains N steps, even where the wall-clock budget would have bought fewer."""
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.train import Trainer

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    layout = Layout(tmp_path / "wd")
    out = layout.run("hiervla_nowp/stage2") / "train"
    kinds = []
    fake = simulated_lerobot_train(out, clock)
    monkeypatch.setattr(train_mod, "run_logged", lambda cmd, log, env, ledger, record, *a, **k: (
        kinds.append(record["kind"]), fake(cmd, log, env, ledger, record, *a, **k))[1])
    state = Trainer(Settings(), layout, Ledger(tmp_path / "ledger.jsonl"), say=lambda m: None).run(
        "hiervla_nowp/stage2", [], 60.0, steps=400)  # 60 s would buy ~60 steps at 0.5 s/step
    assert kinds == ["train"]  # no calibration segment
    assert state["done"] and state["finished_by"] == "steps" and state["steps_reached"] == 400
    assert state["target_steps"] == 400


def test_cpu_stolen_by_other_guests_is_said_and_summarised_per_run(tmp_path, monkeypatch):
    """Other guests on the host take wall-clock budget from a run: the trainer says so after a segment with
    notable steal, the run's summary weights each segment's steal by its wall time, and the report notes it."""
    from lerobot_hiervla.study import train as train_mod
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.report import steal_notes
    from lerobot_hiervla.study.train import STEAL_NOTICE, Trainer, training_summary

    clock = [10_000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    layout = Layout(tmp_path / "wd")
    out = layout.run("act") / "train"
    # The calibration ran on an idle host, the rest beside a neighbour that took 30 % of the CPU.
    monkeypatch.setattr(train_mod, "run_logged", simulated_lerobot_train(
        out, clock, steal=lambda record: 0.0 if record["kind"] == "calibrate" else 0.3))
    said = []
    ledger = Ledger(tmp_path / "ledger.jsonl")
    state = Trainer(Settings(), layout, ledger, say=said.append).run("act", [], 600.0)
    assert state["done"]
    notices = [m for m in said if "steal" in m]
    assert len(notices) == len(ledger.records("act", kind="train")) >= 1  # the calibration's 0 % is not said
    assert "30 %" in notices[0] and "act" in notices[0]
    records = ledger.records("act")
    expected = sum(r["wall_s"] * r["cpu_steal"] for r in records) / sum(r["wall_s"] for r in records)
    summary = training_summary(layout, ledger, "act")["act"]
    assert 0.0 < summary["cpu_steal"] < 0.3 and summary["cpu_steal"] == pytest.approx(expected, abs=1e-3)
    res = {"policies": {"act": {"training": {"act": summary}},
                        "smolvla": {"training": {"smolvla": {"cpu_steal": STEAL_NOTICE / 2}}},
                        "diffusion": {"training": {"diffusion": {"cpu_steal": None}}}}}
    notes = steal_notes(res)
    assert len(notes) == 1 and notes[0].startswith("- act:") and f"{100 * summary['cpu_steal']:.0f} %" in notes[0]
    assert summary["budgeted"] and "bought fewer steps" in notes[0]
    # A fixed-step run (never calibrated) loses only time to steal, not steps: the note says so.
    monkeypatch.setattr(train_mod, "run_logged", simulated_lerobot_train(
        layout.run("act_fixed") / "train", clock, steal=lambda record: 0.3))
    fixed = Trainer(Settings(), layout, ledger, say=said.append).run("act_fixed", [], 600.0, steps=12)
    assert fixed["done"] and fixed["steps_reached"] == 12
    fixed_summary = training_summary(layout, ledger, "act_fixed")["act_fixed"]
    assert not fixed_summary["budgeted"] and fixed_summary["cpu_steal"] == pytest.approx(0.3, abs=1e-3)
    note, = steal_notes({"policies": {"act": {"training": {"act_fixed": fixed_summary}}}})
    assert "step count was fixed" in note and "bought fewer steps" not in note
    # An ablation that trains on from HierVLA's stage 1 lists that run as well: the run is noted once.
    shared = {"hiervla/stage1": {"cpu_steal": 0.2}, "hiervla/stage2": {"cpu_steal": 0.0}}
    res = {"policies": {"hiervla": {"training": shared},
                        "hiervla_nowp": {"training": {"hiervla/stage1": shared["hiervla/stage1"],
                                                      "hiervla_nowp/stage2": {"cpu_steal": 0.1}}}}}
    assert [n.split(":")[0] for n in steal_notes(res)] == ["- hiervla/stage1", "- hiervla_nowp/stage2"]
