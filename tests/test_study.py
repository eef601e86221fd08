"""`hiervla-study` end to end at toy size: real simulator, real `hiervla-demos`, `lerobot-train`, `lerobot-eval`.

One workdir goes through: (1) `--steps demos train`, SIGKILLed once ACT's first checkpoint exists;
(2) the same command with every step: ACT resumes from its checkpoint, the evaluations and the report
run; (3) a rerun: every step is skipped; (4) a rerun with a conflicting setting is refused; (5) a learning-rate
probe of ACT (two 40-step runs, the first SIGKILLed after its first checkpoint and resumed) and the report's
probe table. ~7-9 min here.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
STEPS = 12  # fixed per run, a checkpoint every 2 steps
FLAGS = ["--quick", "--policies", "hiervla", "act", "--demos-per-task", "1", "--eval-episodes", "1",
         "--episode-length", "10", "--image-size", "64", "--vlm-size", "tiny", "--fixed-steps", str(STEPS),
         "--n-checkpoints", "6", "--batch-size", "4", "--no-nas-sweep", "--prefetch-eval", "2",
         "--eval-workers", "2"]
ENV = {**os.environ, "HIERVLA_STUDY_HEARTBEAT_S": "0.5"}


def study(workdir: Path, results: Path, *extra: str, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run([BIN / "hiervla-study", *FLAGS, "--workdir", str(workdir), "--results-dir", str(results),
                           *extra], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, env=ENV)


def ledger(workdir: Path) -> list[dict]:
    return [json.loads(x) for x in (workdir / "ledger.jsonl").read_text().splitlines()]


def first_checkpoint(run: Path) -> bool:
    return (run / "train" / "checkpoints" / "last").is_symlink()  # moved once a checkpoint is complete


@pytest.fixture(scope="module")
def killed_then_resumed(tmp_path_factory):
    wd = tmp_path_factory.mktemp("study") / "wd"
    results = wd.parent / "results"
    cmd = [BIN / "hiervla-study", *FLAGS, "--workdir", str(wd), "--results-dir", str(results), "--steps", "demos", "train"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=ENV)
    deadline = time.time() + 900
    while not first_checkpoint(wd / "runs" / "act") and proc.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    alive = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    first_out = proc.communicate()[0].decode()
    assert alive, f"the study ended before ACT's first checkpoint:\n{first_out[-3000:]}"
    last = wd / "runs" / "act" / "train" / "checkpoints" / "last" / "training_state" / "training_step.json"
    killed_at = json.loads(last.read_text())["step"]
    second = study(wd, results)
    assert second.returncode == 0, (second.stdout + second.stderr)[-4000:]
    return wd, results, killed_at, second


@pytest.mark.slow
@pytest.mark.sim
def test_killed_training_resumes_from_its_checkpoint(killed_then_resumed):
    wd, _, killed_at, second = killed_then_resumed
    assert killed_at < STEPS  # the kill came mid-training
    act = [r for r in ledger(wd) if r["run"] == "act"]
    assert any(r.get("interrupted") for r in act)  # the killed segment was recorded from its heartbeat
    resumed = [r for r in act if "--resume=true" in r.get("cmd", "")]
    assert resumed and resumed[0]["returncode"] == 0
    assert "checkpoints/" in resumed[0]["cmd"] and "train_config.json" in resumed[0]["cmd"]
    assert f"[train] act: resume at step {killed_at}/{STEPS}" in second.stdout
    state = json.loads((wd / "runs" / "act" / "state.json").read_text())
    assert state["done"] and state["steps_reached"] == STEPS
    assert state["wall_s"] == pytest.approx(sum(r["wall_s"] for r in act), abs=0.2)
    assert sorted(map(int, state["checkpoints"])) == list(range(2, STEPS + 1, 2))
    # HierVLA's two stages finished in the first (killed) call and were not trained again.
    assert "[train] hiervla/stage1: done earlier" in second.stdout
    assert "[train] hiervla/stage2: done earlier" in second.stdout


@pytest.mark.slow
@pytest.mark.sim
def test_every_step_writes_its_outputs(killed_then_resumed):
    wd, results, _, _ = killed_then_resumed
    settings = json.loads((wd / "study.json").read_text())
    assert settings["task_ids"] == [0] and settings["image_size"] == 64 and settings["quick"]
    meta = json.loads((wd / "data" / "meta" / "hiervla_demos.json").read_text())["episodes"]
    assert len(meta) == 1 and meta[0]["init_state_index"] >= 10  # eval init states 0..9 never recorded
    assert (wd / "vlm" / "model.safetensors").is_file() and (wd / "vlm" / "preprocessor_config.json").is_file()
    s2 = json.loads((wd / "runs" / "hiervla" / "stage2" / "state.json").read_text())
    assert s2["done"] and s2["steps_reached"] == STEPS
    assert any((wd / "skill_cache").iterdir())  # the stage-2 cache lives in the workdir
    for policy in ("hiervla", "act"):
        info = json.loads((wd / "eval" / policy / "task0" / "eval_info.json").read_text())
        assert info["overall"]["n_episodes"] == 1
    stats = json.loads((wd / "eval" / "hiervla" / "task0" / "policy_stats.json").read_text())
    assert stats["episodes"][0]["steps"] == 10
    res = json.loads((results / "results.json").read_text())
    assert res["eval_init_states"] == [0] and res["train_init_states"]["0"] == [meta[0]["init_state_index"]]
    for policy in ("hiervla", "act"):
        p = res["policies"][policy]
        assert p["eval"]["episodes"] == 1 and p["eval"]["tasks_evaluated"] == 1
        assert all(v == STEPS for v in p["train_steps"].values()) and p["train_wall_s"] > 0
    assert res["policies"]["hiervla"]["eval"]["vlm_calls_per_episode"] == stats["episodes"][0]["vlm_calls"]
    assert "hiervla n_action_steps=2: off in these settings (--quick or --no-nas-sweep)" in res["not_run"]
    # the same final checkpoint with the next skill prefetched 2 steps early: same VLM call count
    assert res["prefetch"]["skill_prefetch_steps"] == 2 and res["prefetch"]["episodes"] == 1
    assert res["prefetch"]["vlm_calls_per_episode"] == res["policies"]["hiervla"]["eval"]["vlm_calls_per_episode"]
    readme = (results / "README.md").read_text()
    assert "| hiervla |" in readme and "| act |" in readme and "lerobot-eval" in readme
    assert "skill prefetch" in readme
    assert (results / "success_per_task.png").stat().st_size > 1000


@pytest.mark.slow
@pytest.mark.sim
def test_rerun_skips_everything_and_conflicts_are_refused(killed_then_resumed):
    wd, results, _, _ = killed_then_resumed
    before = [r for r in ledger(wd) if r["kind"] in ("train", "calibrate", "eval", "demos")]
    info = wd / "eval" / "act" / "task0" / "eval_info.json"
    mtime = info.stat().st_mtime_ns
    third = study(wd, results)
    assert third.returncode == 0, (third.stdout + third.stderr)[-3000:]
    assert "recorded earlier, skipped" in third.stdout
    for run in ("hiervla/stage1", "hiervla/stage2", "act"):
        assert f"[train] {run}: done earlier" in third.stdout
    assert "[eval] act task 0: done earlier, skipped" in third.stdout
    assert [r for r in ledger(wd) if r["kind"] in ("train", "calibrate", "eval", "demos")] == before
    assert info.stat().st_mtime_ns == mtime
    refused = study(wd, results, "--image-size", "32", "--steps", "report")
    assert refused.returncode == 2 and "--image-size=32 conflicts with 64" in refused.stderr


@pytest.mark.slow
@pytest.mark.sim
def test_the_probe_trains_real_short_runs_resumes_a_killed_one_and_the_report_shows_them(killed_then_resumed):
    wd, results, _, _ = killed_then_resumed
    probe_args = ["--steps", "probe", "--policies", "act", "--probe-lrs", "1e-3", "--probe-steps", "40"]
    first = wd / "probe" / "act" / "lr1e-5"  # ACT's default, the first candidate
    proc = subprocess.Popen([BIN / "hiervla-study", *FLAGS, "--workdir", str(wd), "--results-dir", str(results),
                             *probe_args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=ENV)
    deadline = time.time() + 600
    while not first_checkpoint(first) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    alive = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    killed_out = proc.communicate()[0].decode()
    assert alive, f"the probe ended before its first checkpoint:\n{killed_out[-3000:]}"
    probed = study(wd, results, *probe_args)
    assert probed.returncode == 0, (probed.stdout + probed.stderr)[-4000:]
    assert "[probe] act lr 1e-5: resume at step " in probed.stdout
    probe = json.loads((wd / "probe.json").read_text())
    runs = probe["runs"]["act"]
    assert set(runs) == {"1e-5", "1e-3"}  # the given lr and ACT's default
    assert all(r["logged"] == 4 and r["steps"] == 40 and r["loss_last_quarter"] > 0 for r in runs.values())
    assert runs["1e-5"]["segments"] == 2 and runs["1e-3"]["segments"] == 1
    assert any(r.get("interrupted") for r in ledger(wd) if r["run"] == "probe/act/lr1e-5")
    assert probe["best"]["act"] in runs and "--policy-flag act=--policy.optimizer_lr=" in probed.stdout
    assert not (first / "train").exists()  # no checkpoint or output dir left behind
    again = study(wd, results, *probe_args)
    assert again.returncode == 0 and again.stdout.count("done earlier, skipped") == 2
    report = study(wd, results, "--steps", "report")
    assert report.returncode == 0, report.stderr[-3000:]
    assert "## Learning-rate probe (training data only)" in (results / "README.md").read_text()
    assert json.loads((results / "results.json").read_text())["lr_probe"]["runs"] == probe["runs"]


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

    def fake_lerobot_train(cmd, log, env, ledger, record, heartbeat, deadline=None, progress=None, **_):
        steps = int(next(a for a in cmd if a.startswith("--steps=")).split("=")[1])
        start_step = max(train_mod.checkpoints(out), default=0)
        wall = 30.0 + (steps - start_step) * 0.5  # 30 s start-up, 0.5 s/step
        if record["kind"] == "calibrate":
            wall += 500.0
            clock[0] += 500.0
            write_cache("this_run", 500.0)
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            f.write(f"\n$ {' '.join(map(str, cmd))}\n" + "step:1 updt_s:0.480 data_s:0.020\n" * (steps - start_step))
        clock[0] += wall - (500.0 if record["kind"] == "calibrate" else 0.0)
        _checkpoint(out, steps)
        (out / "checkpoints" / "last" / "pretrained_model" / "train_config.json").write_text("{}")
        progress()
        rec = {**record, "wall_s": wall, "returncode": 0, "stopped_at_deadline": False, "stopped_early": False}
        ledger.add(**rec)
        return rec

    monkeypatch.setattr(train_mod, "run_logged", fake_lerobot_train)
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


def test_quick_defaults_yield_to_given_flags():
    from lerobot_hiervla.study.cli import settings_from_args

    s, _ = settings_from_args(["--quick"])
    assert (s.task_ids, s.demos_per_task, s.eval_episodes, s.nas_sweep, s.curve, s.episode_length) == (
        [0], 3, 2, False, False, 100)
    s, _ = settings_from_args(["--quick", "--task-ids=7", "--nas-sweep", "--eval-episodes", "3"])
    assert (s.task_ids, s.nas_sweep, s.eval_episodes, s.demos_per_task) == ([7], True, 3, 3)
    s, _ = settings_from_args([])
    assert (s.suite, s.task_ids, s.image_size, s.demos_per_task, s.init_state_offset) == (
        "libero_object", [0, 1, 2, 3, 4], 128, 40, 10)


def test_demo_workers_reach_hiervla_demos_and_zero_is_refused(tmp_path):
    from lerobot_hiervla.study.cli import main, settings_from_args
    from lerobot_hiervla.study.data import demos_command
    from lerobot_hiervla.study.protocol import Layout

    for argv, workers in (([], "1"), (["--demo-workers", "2"], "2")):
        cmd = demos_command(settings_from_args(argv)[0], Layout(tmp_path))
        assert cmd[cmd.index("--workers") + 1] == workers
    assert main(["--demo-workers", "0", "--workdir", str(tmp_path / "wd"), "--steps", "report"]) == 2
    assert not (tmp_path / "wd").exists()  # refused before anything was written


def test_settings_that_made_data_cannot_change(tmp_path):
    from lerobot_hiervla.study.cli import SettingsConflict, check_and_store_settings
    from lerobot_hiervla.study.protocol import Layout, Settings

    layout = Layout(tmp_path)
    check_and_store_settings(Settings(), layout)
    check_and_store_settings(Settings(image_size=64), layout)  # nothing made yet: allowed
    (layout.data / "meta").mkdir(parents=True)
    with pytest.raises(SettingsConflict, match="--image-size=128 conflicts with 64"):
        check_and_store_settings(Settings(image_size=128), layout)
    check_and_store_settings(Settings(image_size=64, train_minutes=5), layout)  # no models yet
    layout.runs.mkdir()
    with pytest.raises(SettingsConflict, match="--train-minutes=40.0 conflicts with 5"):
        check_and_store_settings(Settings(image_size=64), layout)
    check_and_store_settings(Settings(image_size=64, train_minutes=5, policies=["act"]), layout)


def test_the_validation_split_is_held_out_of_the_training_records_and_frames(tmp_path):
    from lerobot_hiervla.study.data import training_records
    from lerobot_hiervla.study.probe import train_frames
    from lerobot_hiervla.study.protocol import Layout, Settings, training_episodes

    layout = Layout(tmp_path)
    (layout.data / "meta").mkdir(parents=True)
    # Two tasks recorded interleaved, as `hiervla-demos --workers 2` leaves them: index order is not task order.
    eps = [dict(episode_index=i, task_id=i % 2, init_state_index=10 + i // 2, length=100 + i) for i in range(6)]
    (layout.data / "meta" / "hiervla_demos.json").write_text(json.dumps({"episodes": eps}))
    held_out = Settings(task_ids=[0, 1], val_episodes=1)
    # Each task keeps all but its last episode: task 0 has 0, 2, 4 -> 0, 2; task 1 has 1, 3, 5 -> 1, 3.
    assert training_episodes(layout, held_out) == [0, 1, 2, 3]
    assert [e["episode_index"] for e in training_records(layout, held_out)] == [0, 1, 2, 3]
    assert train_frames(layout, held_out) == 100 + 101 + 102 + 103
    everything = Settings(task_ids=[0, 1], val_episodes=0)
    assert training_episodes(layout, everything) is None
    assert train_frames(layout, everything) == sum(100 + i for i in range(6))


def test_a_checkpoint_cut_short_by_a_kill_is_not_resumed_from(tmp_path):
    from lerobot_hiervla.study.train import checkpoints, last_checkpoint, prune_optimizer_states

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
    from lerobot_hiervla.study.train import checkpoints, prune_extra_checkpoints, segment_save_freq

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


def test_policy_flags_reach_their_policy_and_cannot_change_once_trained(tmp_path):
    from lerobot_hiervla.study.cli import SettingsConflict, check_and_store_settings, settings_from_args
    from lerobot_hiervla.study.protocol import Layout, train_flags

    s, _ = settings_from_args(["--policy-flag", "smolvla=--policy.optimizer_lr=1e-3",
                               "--policy-flag", "hiervla=--policy.control_stage_lr=1e-3"])
    layout = Layout(tmp_path / "wd")
    assert train_flags("smolvla", s, layout)[-1] == "--policy.optimizer_lr=1e-3"  # last: it wins
    assert "--policy.optimizer_lr=1e-3" not in train_flags("act", s, layout)
    assert train_flags("hiervla_snn0", s, layout)[-1] == "--policy.control_stage_lr=1e-3"  # ablations share it
    with pytest.raises(SystemExit):  # a flag without its policy is refused early
        settings_from_args(["--policy-flag", "--policy.optimizer_lr=1e-3"])
    check_and_store_settings(s, layout)
    (layout.run("smolvla")).mkdir(parents=True)
    changed, _ = settings_from_args(["--policy-flag", "hiervla=--policy.control_stage_lr=1e-3"])
    with pytest.raises(SettingsConflict, match="smolvla"):  # resuming SmolVLA without its flag
        check_and_store_settings(changed, layout)
    same_plus_act, _ = settings_from_args(["--policy-flag", "smolvla=--policy.optimizer_lr=1e-3",
                                           "--policy-flag", "act=--policy.optimizer_lr=1e-4"])
    check_and_store_settings(same_plus_act, layout)  # ACT and HierVLA are not trained yet: their flags may change
