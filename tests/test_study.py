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
         "--ema-eval", "--eval-workers", "2"]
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
    # stage 2 kept a weight average beside the trained weights and acts with the trained ones by default; the
    # same final checkpoint was evaluated once more acting with the average
    config = json.loads((wd / "runs" / "hiervla" / "stage2" / "train" / "checkpoints" / "last" / "pretrained_model"
                         / "config.json").read_text())
    assert config["ema_decay"] == 0.999 and config["act_with_ema"] is False
    assert res["weight_average"]["eval"]["episodes"] == 1 and res["weight_average"]["decay"] == 0.999
    ema_eval = [r for r in ledger(wd) if r["run"] == "eval/hiervla@ema/task0"]
    assert ema_eval and "--policy.act_with_ema=true" in ema_eval[0]["cmd"]
    plain_eval = [r for r in ledger(wd) if r["run"] == "eval/hiervla/task0"]
    assert "act_with_ema" not in plain_eval[0]["cmd"]
    readme = (results / "README.md").read_text()
    assert "| hiervla |" in readme and "| act |" in readme and "lerobot-eval" in readme
    assert "skill prefetch" in readme and "weight average" in readme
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
    assert all(r["replay"]["frames"] > 0 and r["replay"]["zero_motion_err"] > 0 for r in runs.values())  # replayed
    beat = [lr for lr, r in runs.items() if r["replay"]["beats_zero_motion"]]
    if beat:  # 40 steps may or may not get a model past zero motion; the choice must follow the rule either way
        assert probe["best"]["act"] == min(beat, key=lambda lr: runs[lr]["loss_last_quarter"])
        assert "--policy-flag act=--policy.optimizer_lr=" in probed.stdout
    else:
        assert "act" not in probe["best"] and "beat zero motion in the replay at 40 steps" in probed.stdout
    assert not (first / "train").exists()  # no checkpoint or output dir left behind
    again = study(wd, results, *probe_args)
    assert again.returncode == 0 and again.stdout.count("done earlier, skipped") == 2
    report = study(wd, results, "--steps", "report")
    assert report.returncode == 0, report.stderr[-3000:]
    assert "## Learning-rate probe (training data only)" in (results / "README.md").read_text()
    assert json.loads((results / "results.json").read_text())["lr_probe"]["runs"] == probe["runs"]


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


def test_smolvla_is_built_from_the_study_vlm_in_float32_from_the_study_flags(tmp_path):
    """SmolVLA gets the study VLM's architecture, built in float32 as every other policy trains: LeRobot
    loads saved VLM weights in bf16 only, which CPUs without bf16 arithmetic multiply many times slower."""
    import contextlib

    import draccus
    import torch
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
    from transformers import AutoConfig

    from lerobot_hiervla.bench import baselines as B
    from lerobot_hiervla.study.data import make_vlm
    from lerobot_hiervla.study.protocol import Layout, Settings, train_flags

    s = Settings(vlm_size="tiny")
    layout = Layout(tmp_path / "wd")
    make_vlm(s, layout, say=lambda *_: None)
    flags = train_flags("smolvla", s, layout)
    assert flags[0] == "--policy.type=smolvla"
    cfg = draccus.parse(SmolVLAConfig, args=[f.replace("--policy.", "--", 1) for f in flags[1:]])
    inputs, outputs = B.lerobot_features(image_size=64)
    cfg.input_features, cfg.output_features = dict(inputs), dict(outputs)
    with contextlib.redirect_stdout(None):
        policy = SmolVLAPolicy(cfg)
    assert {p.dtype for p in policy.parameters()} == {torch.float32}
    text = policy.model.vlm_with_expert.get_vlm_model().text_model
    folder = AutoConfig.from_pretrained(layout.vlm).text_config
    assert (len(text.layers), text.config.hidden_size) == (folder.num_hidden_layers, folder.hidden_size)
    pre, _ = make_smolvla_pre_post_processors(cfg, dataset_stats=B.dummy_stats(inputs, outputs))
    batch = B.make_train_batches(1, inputs, outputs, 2, n_obs_steps=1, horizon=cfg.chunk_size)[0]
    loss, _ = policy.forward(pre(batch))
    loss.backward()
    vision = policy.model.vlm_with_expert.get_vlm_model().vision_model
    assert torch.isfinite(loss) and any(p.grad is not None and p.grad.abs().sum() > 0 for p in vision.parameters())


def test_diffusion_policy_warms_its_learning_rate_up_within_a_budget_sized_run(tmp_path):
    """At the study's budget Diffusion Policy trains ~500 steps: under LeRobot's default 500-step warmup the
    rate would still be climbing at the last step (no cosine decay at all); the study's warmup reaches the set
    rate early and leaves the run its cosine decay."""
    import torch
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_hiervla.study.protocol import Layout, Settings, train_flags

    [flag] = [f for f in train_flags("diffusion", Settings(), Layout(tmp_path))
              if f.startswith("--policy.scheduler_warmup_steps=")]

    def lr_per_step(cfg, steps=480):
        opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=cfg.optimizer_lr)
        sched, lrs = cfg.get_scheduler_preset().build(opt, num_training_steps=steps), []
        for _ in range(steps):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        return lrs

    study = DiffusionConfig(scheduler_warmup_steps=int(flag.split("=")[1]))
    lrs = lr_per_step(study)
    assert max(lrs) == pytest.approx(study.optimizer_lr, rel=0.01) and lrs.index(max(lrs)) <= 60
    assert lrs[-1] < 0.01 * study.optimizer_lr  # decayed by the end
    default = lr_per_step(DiffusionConfig())
    assert max(default) < study.optimizer_lr and default[-1] == max(default)  # still warming up at the end


def test_the_contact_sheet_takes_its_failure_from_the_sweep_when_the_plain_evaluation_has_none(tmp_path, monkeypatch):
    import av
    import numpy as np

    from lerobot_hiervla.study.figures import contact_sheet
    from lerobot_hiervla.study.protocol import Layout, Settings

    layout = Layout(tmp_path / "wd")

    def evaluated(variant: str, task: int, successes: list[bool]) -> list[Path]:
        d = layout.eval_dir(variant, task)
        d.mkdir(parents=True)
        videos = []
        for i, _ in enumerate(successes):
            videos.append(d / f"eval_episode_{i}.mp4")
            with av.open(str(videos[-1]), "w") as c:
                stream = c.add_stream("mpeg4", rate=10)
                stream.width = stream.height = 32
                stream.pix_fmt = "yuv420p"
                for k in range(8):
                    frame = np.full((32, 32, 3), 30 * k, dtype=np.uint8)
                    c.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
                c.mux(stream.encode())
        metrics = {"successes": successes, "video_paths": [str(v) for v in videos]}
        (d / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": metrics}]}))
        return videos

    s = Settings(task_ids=[0, 1])
    for t in (0, 1):
        evaluated("hiervla", t, [True, True])
    assert contact_sheet(layout, s, tmp_path / "a.png") is None  # no failure anywhere yet: no sheet
    evaluated("hiervla@nas2", 0, [True, True])
    evaluated("hiervla@nas5", 1, [True, False])
    evaluated("hiervla@nas10", 0, [False])  # later in the sweep's order than nas5
    from matplotlib.figure import Figure

    titles, real_savefig = [], Figure.savefig

    def record(fig, *args, **kwargs):  # the row titles, as drawn
        titles.extend(ax.get_title(loc="left") for ax in fig.axes if ax.get_title(loc="left"))
        return real_savefig(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", record)
    out = contact_sheet(layout, s, tmp_path / "b.png")
    assert out is not None and out.stat().st_size > 1000
    assert titles == ["success, task 0, n_action_steps 1", "failure, task 1, n_action_steps 5"], titles


def test_the_learning_curve_draws_only_checkpoints_evaluated_on_every_task_and_names_the_rest(tmp_path):
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.report import curve, variant_results
    from lerobot_hiervla.study.protocol import Layout

    layout = Layout(tmp_path / "wd")
    run = layout.run("smolvla")
    run.mkdir(parents=True)
    # checkpoint 300's files were deleted (an extra checkpoint): it can never be evaluated, so it is not missing
    (run / "state.json").write_text(json.dumps({
        "steps_reached": 400, "checkpoint_times": {"40": 100.0, "200": 500.0, "300": 700.0, "400": 900.0},
        "checkpoints": {"40": "a", "200": "b", "400": "c"}}))

    def evaluated(variant: str, task: int, successes: list[bool]) -> None:
        d = layout.eval_dir(variant, task)
        d.mkdir(parents=True)
        (d / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": {"successes": successes}}]}))

    for t in (0, 1):
        evaluated("smolvla", t, [True, True])
        evaluated("smolvla@step40", t, [False, t == 1])
    evaluated("smolvla@step200", 0, [True, True])  # task 1 of step 200 not evaluated yet
    final = variant_results(layout, "smolvla", [0, 1])
    points, missing = curve(layout, Ledger(layout.ledger), "smolvla", [0, 1], final)
    assert [(p["step"], p["success_rate"], p["episodes"]) for p in points] == [(40, 0.25, 4), (400, 1.0, 4)]
    assert [p["train_wall_s"] for p in points] == [100.0, 900.0] and missing == [200]


def test_the_learning_curve_is_evaluated_coarse_to_fine_so_a_cut_study_has_points_across_the_run(tmp_path,
                                                                                                  monkeypatch):
    from lerobot_hiervla.study.evaluate import Evaluator, coarse_to_fine
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings

    # a stage 2 like a real one: calibration (40) and correction (1375) checkpoints besides the regular ones
    steps = [40, 1375, 1554, 3108, 4662, 6216, 7767]
    assert coarse_to_fine(steps[:-1], 7767) == [3108, 1554, 4662, 6216, 1375, 40]
    assert coarse_to_fine([], 100) == [] and coarse_to_fine([50], 100) == [50]

    layout = Layout(tmp_path / "wd")
    out = layout.run("hiervla") / "stage2" / "train"
    for step in steps:
        ck = out / "checkpoints" / f"{step:06d}"
        (ck / "pretrained_model").mkdir(parents=True)
        (ck / "pretrained_model" / "train_config.json").write_text("{}")
        (ck / "training_state").mkdir()
        (ck / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    (out / "checkpoints" / "last").symlink_to(out / "checkpoints" / "007767")
    (out.parent / "state.json").write_text(json.dumps({"done": True, "steps_reached": 7767}))
    evaluated = []
    monkeypatch.setattr(Evaluator, "one", lambda self, variant, policy, ckpt, task, extra=(): evaluated.append(
        (variant, task, ckpt.parent.name)))
    s = Settings(policies=["hiervla"], task_ids=[0, 1], nas_sweep=False, curve=True)
    skipped = Evaluator(s, layout, Ledger(layout.root / "ledger.jsonl")).run_all()
    assert evaluated[:2] == [("hiervla", 0, "last"), ("hiervla", 1, "last")]  # the final checkpoint
    order = [v for v, t, _ in evaluated[2::2]]
    assert order == [f"hiervla@step{k}" for k in (3108, 1554, 4662, 6216, 1375, 40)]
    assert all(ck == f"{int(v.split('@step')[1]):06d}" for v, _, ck in evaluated[2:])  # each its own checkpoint
    assert [t for _, t, _ in evaluated[2:]] == [0, 1] * 6
    # these checkpoints hold no weight average (no ema_decay in their config): said, not evaluated as if they did
    assert [x for x in skipped if x.startswith("hiervla@ema: not evaluated")]

    # checkpoints whose stage 2 kept a weight average: the final one acting with it, then each intermediate
    # checkpoint with the trained weights and with the average, one after the other
    for step in steps:
        (out / "checkpoints" / f"{step:06d}" / "pretrained_model" / "config.json").write_text(
            json.dumps({"type": "hiervla", "ema_decay": 0.999, "act_with_ema": False}))
    evaluated.clear()
    calls = []
    monkeypatch.setattr(Evaluator, "one", lambda self, variant, policy, ckpt, task, extra=(): calls.append(
        (variant, task, ckpt.parent.name, list(extra))))
    assert not Evaluator(s, layout, Ledger(layout.root / "ledger.jsonl")).run_all()
    assert [c[:3] for c in calls[:4]] == [("hiervla", 0, "last"), ("hiervla", 1, "last"),
                                          ("hiervla@ema", 0, "last"), ("hiervla@ema", 1, "last")]
    assert [c[0] for c in calls[4::2]] == [v for k in (3108, 1554, 4662, 6216, 1375, 40)
                                           for v in (f"hiervla@step{k}", f"hiervla@ema@step{k}")]
    assert all(c[2] == f"{int(c[0].split('@step')[1]):06d}" for c in calls[4:])
    assert all(c[3] == (["--policy.act_with_ema=true"] if "@ema" in c[0] else []) for c in calls)


def test_the_learning_curve_counts_only_the_training_each_checkpoint_holds(tmp_path):
    """Time that cuts lost (given back to the budget) is in no model: a stage 2 that started again after a cut
    before its first checkpoint, and a stage 1 whose deadline cut a tail after a checkpoint, must not push the
    curve's points to the right."""
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout
    from lerobot_hiervla.study.report import curve, refunds, variant_results

    layout = Layout(tmp_path / "wd")
    layout.root.mkdir(parents=True)
    segments = {  # (kind, wall s) per segment, in order; budget seconds accumulate over them
        "hiervla/stage1": [("calibrate", 100.0), ("train", 900.0), ("train", 50.0)],
        "hiervla/stage2": [("train", 3000.0), ("calibrate", 200.0), ("train", 1800.0)],
    }
    layout.ledger.write_text("".join(json.dumps({"run": r, "kind": k, "wall_s": w}) + "\n"
                                     for r, segs in segments.items() for k, w in segs))
    states = {  # stage 1: its deadline cut segment 1 120 s after the step-800 checkpoint (at 880 s), given back;
        # stage 2: the study's end cut segment 0 before any checkpoint (3000 s, given back), then it began again
        "hiervla/stage1": {"steps_reached": 900, "refund_s": 120.0, "refunded_segments": [1],
                           "checkpoint_times": {"40": 100.0, "800": 880.0, "900": 1049.0}},
        "hiervla/stage2": {"steps_reached": 2000, "refund_s": 3000.0, "refunded_segments": [0],
                           "checkpoint_times": {"40": 3200.0, "1000": 4100.0, "2000": 5000.0}},
    }
    for r, st in states.items():
        layout.run(r).mkdir(parents=True)
        (layout.run(r) / "state.json").write_text(json.dumps(st))
    ledger = Ledger(layout.ledger)
    assert refunds(ledger, "hiervla/stage1", states["hiervla/stage1"]) == [(1000.0, 120.0)]
    assert refunds(ledger, "hiervla/stage2", states["hiervla/stage2"]) == [(3000.0, 3000.0)]
    for step in ("hiervla@step1000", "hiervla"):
        d = layout.eval_dir(step, 0)
        d.mkdir(parents=True)
        (d / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": {"successes": [True]}}]}))
    points, missing = curve(layout, ledger, "hiervla", [0], variant_results(layout, "hiervla", [0]))
    # stage 1 holds 1049 - 120 = 929 s; stage 2's checkpoints 1100 s and 2000 s after it began again
    assert [(p["step"], p["train_wall_s"]) for p in points] == [(1000, 929.0 + 1100.0), (2000, 929.0 + 2000.0)]
    assert missing == [40]


def test_the_report_puts_each_checkpoint_with_its_weight_average_beside_the_trained_weights(tmp_path):
    """`hiervla@ema` evaluations (the same checkpoints acting with their weight average) are reported beside
    the trained weights' results of the same checkpoints, and their curve is drawn from its own evaluations."""
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import Layout, Settings
    from lerobot_hiervla.study.report import collect, markdown

    layout = Layout(tmp_path / "wd")
    for run, state in {"hiervla/stage1": {"done": True, "steps_reached": 100, "checkpoint_times": {"100": 60.0}},
                       "hiervla/stage2": {"done": True, "steps_reached": 400,
                                          "checkpoint_times": {"200": 300.0, "400": 600.0}}}.items():
        layout.run(run).mkdir(parents=True)
        (layout.run(run) / "state.json").write_text(json.dumps(state))
    kept, aside = "lerobot-train --policy.type=hiervla --steps=100", "lerobot-train --policy.type=hiervla --steps=40"
    layout.ledger.write_text("".join(json.dumps(r) + "\n" for r in [
        {"run": "hiervla/stage2.no-average-1", "kind": "calibrate", "cmd": aside, "wall_s": 30.0},
        {"run": "hiervla/stage1", "kind": "train", "cmd": kept, "wall_s": 60.0}]))
    results = {"hiervla": [True, False], "hiervla@step200": [False, False],
               "hiervla@ema": [True, True], "hiervla@ema@step200": [True, False]}
    for variant, successes in results.items():
        d = layout.eval_dir(variant, 0)
        d.mkdir(parents=True)
        (d / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": {"successes": successes}}]}))
    s = Settings(policies=["hiervla"], task_ids=[0], nas_sweep=False, curve=True)
    res = collect(s, layout, Ledger(layout.ledger))
    avg = res["weight_average"]
    assert avg["eval"]["successes"] == 2 and avg["eval"]["episodes"] == 2
    assert [(p["step"], p["success_rate"]) for p in avg["curve"]] == [(200, 0.5), (400, 1.0)]
    assert [(p["step"], p["success_rate"]) for p in res["learning_curves"]["hiervla"]] == [(200, 0.0), (400, 0.5)]
    assert res["learning_curves"]["hiervla@ema"] == avg["curve"]
    assert [(p["train_wall_s"]) for p in avg["curve"]] == [360.0, 660.0]  # stage 1's 60 s included
    text = markdown(res, s, layout)
    assert "| stage-2 step 200 | 0.0 | 50.0 | 2 |" in text and "| final | 50.0 | 100.0 | 2 |" in text
    assert "task 0: 1 / 2" in text
    # the set-aside try's command is listed, marked as in no reported model; the kept run's is not marked
    assert f"{aside}  # hiervla/stage2.no-average-1: set aside, in no reported model" in text.splitlines()
    assert kept in text.splitlines()
    # without its evaluations the variant is listed as not run, never filled in
    import shutil
    shutil.rmtree(layout.evals / "hiervla@ema")
    res = collect(s, layout, Ledger(layout.ledger))
    assert "weight_average" not in res
    assert any(x.startswith("hiervla@ema (HierVLA acting with its weight average): not evaluated")
               for x in res["not_run"])


def test_the_sweep_at_more_seeds_evaluates_every_row_again_and_pools_only_whole_sweeps(tmp_path, monkeypatch):
    """`--sweep-seeds`: every n_action_steps row again at each seed (that seed's lerobot-eval `--seed`, never the
    study's), and the report pools a row over the seeds whose whole sweep is in, so each pooled row counts the
    same episodes."""
    from lerobot_hiervla.study.cli import run_study
    from lerobot_hiervla.study.evaluate import Evaluator
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.protocol import NAS_SWEEP, Layout, Settings
    from lerobot_hiervla.study.report import collect, markdown

    layout = Layout(tmp_path / "wd")
    out = layout.run("hiervla") / "stage2" / "train"
    ck = out / "checkpoints" / "000400"
    (ck / "pretrained_model").mkdir(parents=True)
    (ck / "pretrained_model" / "train_config.json").write_text("{}")
    (ck / "training_state").mkdir()
    (ck / "training_state" / "training_step.json").write_text(json.dumps({"step": 400}))
    (out / "checkpoints" / "last").symlink_to(ck)
    (out.parent / "state.json").write_text(json.dumps({"done": True, "steps_reached": 400}))
    s = Settings(policies=["hiervla"], task_ids=[0, 1], eval_episodes=2, curve=False, ema_eval=False,
                 sweep_seeds=[7, 8])
    calls = []
    monkeypatch.setattr(Evaluator, "one", lambda self, variant, policy, ckpt, task, extra=(): calls.append(
        (variant, task, list(extra))))
    assert not Evaluator(s, layout, Ledger(layout.root / "ledger.jsonl")).run_all()
    seeded = [c for c in calls if "@seed" in c[0]]
    assert [c[0] for c in seeded[::2]] == [("hiervla" if k == 1 else f"hiervla@nas{k}") + f"@seed{seed}"
                                          for seed in (7, 8) for k in NAS_SWEEP]
    assert all(c[2][0] == f"--seed={c[0].rsplit('@seed', 1)[1]}" for c in seeded)
    assert all(("--policy.n_action_steps=1" not in c[2]) and (c[0].startswith("hiervla@seed") or
               f"--policy.n_action_steps={c[0].split('@nas')[1].split('@')[0]}" in c[2]) for c in seeded)
    assert not any("--seed=" in a for c in calls if "@seed" not in c[0] for a in c[2])
    ev = Evaluator(s, layout, Ledger(layout.root / "ledger.jsonl"))
    cmd = ev.command("hiervla", out, 0, tmp_path / "o", ["--seed=7", "--policy.n_action_steps=5"])
    assert [a for a in cmd if a.startswith("--seed=")] == ["--seed=7"]
    assert [a for a in ev.command("hiervla", out, 0, tmp_path / "o", []) if a.startswith("--seed=")] == ["--seed=0"]

    def write(variant, task, successes):
        d = layout.eval_dir(variant, task)
        d.mkdir(parents=True, exist_ok=True)
        (d / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": {"successes": successes}}]}))

    for seed, hits in ((None, 2), (7, 1)):  # seed 0 (the study's): 2 of 2 per task; seed 7: 1 of 2
        for k in NAS_SWEEP:
            for t in (0, 1):
                name = ("hiervla" if k == 1 else f"hiervla@nas{k}") + ("" if seed is None else f"@seed{seed}")
                write(name, t, [True] * hits + [False] * (2 - hits) if k != 10 else [True, False])
    write("hiervla@seed8", 0, [True, True])  # seed 8: one task of one row only
    res = collect(s, layout, Ledger(layout.root / "ledger.jsonl"))
    assert res["nas_sweep_seeds"]["7"]["1"] == {"success_rate": 0.5, "successes": 2, "episodes": 4}
    assert res["nas_sweep_seeds"]["8"] == {"1": {"success_rate": 1.0, "successes": 2, "episodes": 2}}
    pooled = res["nas_sweep_pooled"]
    assert pooled["seeds"] == [0, 7]  # seed 8's sweep is not whole: not pooled, and said so
    assert pooled["rows"]["1"] == {"successes": 6, "episodes": 8, "success_rate": 0.75}
    assert pooled["rows"]["10"] == {"successes": 4, "episodes": 8, "success_rate": 0.5}
    assert pooled["spread_points"] == 25.0
    assert any("sweep at seed 8: not every row" in x for x in res["not_run"])
    assert not any("sweep at seed 7" in x for x in res["not_run"])
    text = markdown(res, s, layout)
    # seed 8's row 1 has one task of two: its count, never a rate that reads as the whole row's
    assert "| 1 | 100.0 | 4 | – | 50.0 | 2/2 so far (of 4) | 75.0 (6/8) |" in text
    assert "| 2 | 100.0 | 4 | – | 50.0 | – | 75.0 (6/8) |" in text
    assert "highest row is 25.0 points above the lowest" in text

    for bad, why in ((dict(sweep_seeds=[0]), "other than the study's own"), (dict(sweep_seeds=[3, 3]), "distinct"),
                     (dict(sweep_seeds=[3], nas_sweep=False), "--no-nas-sweep")):
        with pytest.raises(ValueError, match=why):
            run_study(Settings(policies=["hiervla"], **bad), tmp_path / "refused", steps=["report"])
