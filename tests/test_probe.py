"""`hiervla-study --steps probe` through a fake `lerobot-train` (in-process, seconds): the candidates, the
score, the choice, reruns, and a run cut mid-way that resumes from its newest checkpoint. The real
`lerobot-train` probe (kill and resume included) is in tests/test_study.py."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest

from lerobot_hiervla.study import probe as probe_mod
from lerobot_hiervla.study.ledger import Ledger
from lerobot_hiervla.study.protocol import Layout, Settings
from lerobot_hiervla.study.report import probe_table


def flag(cmd: list[str], name: str) -> str | None:
    return next((a.split("=", 1)[1] for a in cmd if a.startswith(f"--{name}=")), None)


class FakeTrain:
    """Stands in for `run_logged(lerobot-train ...)`: logs `loss(lr, step)` every 10 steps and saves a
    checkpoint every --save_freq steps, laid out as lerobot-train does. With `cut_after=(lr, step)` the study
    is "killed" at that step: the heartbeat is left behind, nothing reaches the ledger, and what was logged
    after the last checkpoint is garbage (it must not count). `stop_when` is asked after each logged loss, as
    `run_logged` asks it after each heartbeat; when true the run stops there (`last_step` records where)."""

    def __init__(self, loss):
        self.loss, self.calls, self.cut_after, self.last_step = loss, [], None, {}

    def __call__(self, cmd, log, env, ledger, record, heartbeat, progress=None, stop_when=None, **_):
        cmd = list(map(str, cmd))
        self.calls.append(cmd)
        steps, save_freq = int(flag(cmd, "steps")), int(flag(cmd, "save_freq"))
        if flag(cmd, "resume") == "true":
            config = Path(flag(cmd, "config_path"))
            out = config.parents[3]  # <out>/checkpoints/last/pretrained_model/train_config.json
            train_config = json.loads(config.read_text())
            lr, start = train_config["lr"], int(config.parents[1].resolve().name)
        else:
            out, lr, start = Path(flag(cmd, "output_dir")), float(flag(cmd, "policy.optimizer_lr")), 0
            if flag(cmd, "policy.type") == "act":  # ACT's backbone follows
                assert f"--policy.optimizer_lr_backbone={probe_mod.lr_label(lr)}" in cmd
        log.parent.mkdir(parents=True, exist_ok=True)
        early = False
        with open(log, "a", buffering=1) as f:
            f.write(f"\n$ {' '.join(cmd)}\n")
            for step in range(start + 1, steps + 1):
                cut = self.cut_after is not None and self.cut_after == (lr, step)
                if step % 10 == 0:
                    loss = 77.0 if self.cut_after and self.cut_after[0] == lr and step > self.cut_after[1] - 50 \
                        and step > self._last_checkpoint(out) else self.loss(lr, step)
                    f.write(f"step:{step} smpl:{16 * step} loss:{loss:.4f} grdn:1.000 lr:{lr:.1e} "
                            f"updt_s:0.1 data_s:0.0\n")
                    self.last_step[lr] = step
                    early = stop_when is not None and stop_when()
                    if early:
                        break
                if step % save_freq == 0 or step == steps:
                    self._save(out, step, lr)
                    progress()
                if cut:
                    now = time.time()
                    heartbeat.write_text(json.dumps({"record": record, "start": now - 30.0, "last": now,
                                                     "pid": 1, "step": progress()}))
                    raise KeyboardInterrupt("the study was killed")
        rec = {**record, "wall_s": 0.1 * (self.last_step[lr] - start), "returncode": -15 if early else 0,
               "stopped_at_deadline": False, "stopped_early": early}
        ledger.add(**rec)
        return rec

    @staticmethod
    def _last_checkpoint(out: Path) -> int:
        last = out / "checkpoints" / "last"
        return int(last.resolve().name) if last.is_symlink() else 0

    @staticmethod
    def _save(out: Path, step: int, lr: float) -> None:
        d = out / "checkpoints" / f"{step:06d}"
        (d / "pretrained_model").mkdir(parents=True)
        (d / "pretrained_model" / "train_config.json").write_text(json.dumps({"lr": lr}))
        (d / "training_state").mkdir()
        (d / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
        last = out / "checkpoints" / "last"
        last.unlink(missing_ok=True)
        last.symlink_to(d.name)


class FakeReplay:
    """Stands in for `replay_actions` (a real policy and dataset): reads the learning rate from the fake
    checkpoint; the rates in `collapsed` give an arm error above zero motion's. `calls`: (lr, step, allowed)."""

    def __init__(self):
        self.collapsed, self.calls = set(), []

    def __call__(self, model, repo_id, root, *, episodes_per_task, frames, allowed_episodes=None, overrides=(),
                 say=None):
        lr = json.loads((Path(model) / "train_config.json").read_text())["lr"]
        self.calls.append((lr, int(Path(model).parent.name), allowed_episodes))
        self.overrides = list(overrides)
        arm = 0.2 if lr in self.collapsed else 0.05
        return {"frames": frames, "episodes_per_task": episodes_per_task, "arm_err": arm, "zero_motion_err": 0.1,
                "gripper_sign_agree": 0.5, "beats_zero_motion": arm < 0.1, "per_task": {}}


@pytest.fixture(autouse=True)
def fake_replay(monkeypatch) -> FakeReplay:
    fake = FakeReplay()
    monkeypatch.setattr(probe_mod, "replay_actions", fake)
    return fake


def recorded_data(root: Path, frames_per_episode: int = 1000) -> Layout:
    layout = Layout(root)
    (layout.data / "meta").mkdir(parents=True)
    (layout.data / "meta" / "hiervla_demos.json").write_text(json.dumps({"episodes": [
        {"episode_index": i, "task_id": 0, "init_state_index": 10 + i, "length": frames_per_episode}
        for i in range(10)]}))
    return layout


def test_the_learning_rate_probe_adds_the_default_scores_late_losses_and_reruns_nothing(tmp_path, monkeypatch):
    def loss(lr, step):  # lowest near 1e-4; 1e-3 blows up late in the run
        if lr == 1e-3:
            return float("nan") if step > 370 else 0.9
        return abs(math.log10(lr) + 4) + 0.2 + 10.0 / step

    fake = FakeTrain(loss)
    monkeypatch.setattr(probe_mod, "run_logged", fake)
    layout, ledger, said = recorded_data(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl"), []
    earlier = layout.root / "probe" / "act" / "lr1e-4" / "train.log"  # a failed attempt: it must not count
    earlier.parent.mkdir(parents=True)
    earlier.write_text("\n$ an earlier attempt\nstep:10 smpl:160 loss:99.000 updt_s:0.1 data_s:0.0\n")
    settings = Settings(policies=["act"], probe_lrs=[1e-4, 1e-3], probe_steps=400, batch_size=16)
    out = probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    assert sorted(float(flag(c, "policy.optimizer_lr")) for c in fake.calls) == [1e-5, 1e-4, 1e-3]  # + default
    assert all(flag(c, "save_freq") == "100" for c in fake.calls)  # a checkpoint every quarter
    runs = out["runs"]["act"]
    assert runs["1e-3"]["diverged"] and runs["1e-3"]["loss_last_quarter"] is None
    assert runs["1e-3"]["non_finite_at_step"] == 380 and fake.last_step[1e-3] == 380  # stopped at its first nan
    assert runs["1e-3"]["logged"] == 38 and runs["1e-3"]["wall_s"] == pytest.approx(38.0)
    assert "[probe] act lr 1e-3: non-finite loss at step 380; stopped there (diverged)" in said
    assert "non_finite_at_step" not in runs["1e-4"]
    expected = sum(loss(1e-4, step) for step in range(310, 401, 10)) / 10
    assert runs["1e-4"]["loss_last_quarter"] == pytest.approx(expected, abs=2e-4) and runs["1e-4"]["logged"] == 40
    assert runs["1e-4"]["segments"] == 1 and runs["1e-4"]["wall_s"] == pytest.approx(40.0)
    assert out["best"] == {"act": "1e-4"} and out["frames_unseen"] == {"act": True}  # 400 x 16 < 10,000 frames
    assert out["suggested_flags"] == ["act=--policy.optimizer_lr=1e-4", "act=--policy.optimizer_lr_backbone=1e-4"]
    assert json.loads((layout.root / "probe.json").read_text()) == out
    assert not any((layout.root / "probe" / "act" / lr / "train").exists() for lr in runs)  # nothing left behind
    table = "\n".join(probe_table(out))
    assert "| act | 400 | 1e-4 (chosen) |" in table and "| act | 400 | 1e-3 | diverged |" in table

    fake.calls.clear()
    probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    assert fake.calls == []  # a rerun trains nothing again
    settings.probe_steps = 800  # another step count is another probe; 800 x 16 > 10,000 frames
    again = probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    assert len(fake.calls) == 3 and again["frames_unseen"] == {"act": False} and any("memorisation" in m for m in said)
    assert all(flag(c, "save_freq") == "200" and flag(c, "resume") is None for c in fake.calls)
    assert len(ledger.records(kind="probe")) == 6
    assert "more samples than training frames" in "\n".join(probe_table(again))

    with pytest.raises(ValueError, match=r"no learning-rate probe for \['hiervla'\]"):
        probe_mod.Prober(Settings(policies=["hiervla", "act"]), layout, ledger).run_all()
    assert probe_mod.lr_label(0.00025) == "2.5e-4" and probe_mod.lr_label(1e-5) == "1e-5"


def test_a_cut_probe_run_resumes_from_its_newest_checkpoint_and_scores_as_if_uncut(tmp_path, monkeypatch):
    def loss(lr, step):
        return abs(math.log10(lr) + 4) + 0.2 + 10.0 / step

    fake = FakeTrain(loss)
    monkeypatch.setattr(probe_mod, "run_logged", fake)
    layout, ledger, said = recorded_data(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl"), []
    settings = Settings(policies=["act"], probe_lrs=[1e-4], probe_steps=400, batch_size=16)
    fake.cut_after = (1e-5, 250)  # killed 50 steps after the checkpoint at 200
    with pytest.raises(KeyboardInterrupt):
        probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    run = layout.root / "probe" / "act" / "lr1e-5"
    kept = sorted(p.name for p in (run / "train" / "checkpoints").iterdir())
    assert kept == ["000200", "last"]  # older checkpoints go while it trains: a probe resumes from the newest only

    fake.cut_after, fake.calls = None, []
    out = probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    resumed = fake.calls[0]
    assert flag(resumed, "resume") == "true" and flag(resumed, "steps") == "400"
    assert flag(resumed, "config_path").endswith("checkpoints/last/pretrained_model/train_config.json")
    assert "[probe] act lr 1e-5: resume at step 200/400" in said
    result = out["runs"]["act"]["1e-5"]
    uncut = sum(loss(1e-5, step) for step in range(310, 401, 10)) / 10
    assert result["logged"] == 40 and result["segments"] == 2
    assert result["loss_last_quarter"] == pytest.approx(uncut, abs=2e-4)  # the cut segment's tail left out
    assert result["wall_s"] == pytest.approx(30.0 + 20.0, abs=0.2)  # the cut segment to its last beat + the rest
    assert [r.get("interrupted", False) for r in ledger.records("probe/act/lr1e-5")] == [True, False]
    plan = json.loads((run / "plan.json").read_text())
    assert [s["start_step"] for s in plan["segments"]] == [0, 200]
    assert not (run / "train").exists()

    # A cut run whose step count changed since cannot resume: it starts from zero.
    settings.probe_steps, fake.cut_after, fake.calls = 200, (1e-4, 120), []
    with pytest.raises(KeyboardInterrupt):
        probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    settings.probe_steps, fake.cut_after, fake.calls = 400, None, []
    probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    assert [flag(c, "resume") for c in fake.calls] == [None]  # 1e-5 at 400 steps was done; 1e-4 from zero


def test_each_policy_keeps_its_own_probe_step_count_and_choice(tmp_path, monkeypatch, fake_replay):
    """A slow policy probed in its own invocation at fewer steps leaves the other policy's runs, step count
    and chosen learning rate as they were; a probe.json from before steps were per policy is converted."""
    fake = FakeTrain(lambda lr, step: abs(math.log10(lr) + 3.5) + 10.0 / step)
    monkeypatch.setattr(probe_mod, "run_logged", fake)
    layout, ledger = recorded_data(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl")
    probe_mod.Prober(Settings(policies=["act"], probe_lrs=[3e-4], probe_steps=400), layout, ledger, print).run_all()
    path = layout.root / "probe.json"
    old_style = json.loads(path.read_text())
    old_style["steps"], old_style["frames_unseen"] = 400, True  # as written before
    path.write_text(json.dumps(old_style))
    out = probe_mod.Prober(Settings(policies=["diffusion"], probe_lrs=[3e-4], probe_steps=200), layout, ledger,
                           print).run_all()
    assert fake_replay.overrides == ["--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10"]
    assert out["steps"] == {"act": 400, "diffusion": 200}
    assert out["best"] == {"act": "3e-4", "diffusion": "3e-4"}  # ACT's choice survives diffusion's probe
    assert set(out["runs"]["diffusion"]) == {"1e-4", "3e-4"}  # Diffusion Policy's default is 1e-4
    assert out["suggested_flags"] == ["act=--policy.optimizer_lr=3e-4", "act=--policy.optimizer_lr_backbone=3e-4",
                                      "diffusion=--policy.optimizer_lr=3e-4"]
    table = "\n".join(probe_table(out))
    assert "| act | 400 | 3e-4 (chosen) |" in table and "| diffusion | 200 | 3e-4 (chosen) |" in table
    assert "| diffusion | 200 | 1e-4 |" in table


def test_a_rate_whose_replay_does_not_beat_zero_motion_is_not_chosen(tmp_path, monkeypatch, fake_replay):
    """The lowest loss belongs to a collapsed model (its replay is no better than zero motion): the next-lowest
    finite rate is chosen, the rejected one is reported; with every rate collapsed nothing is chosen."""
    fake = FakeTrain(lambda lr, step: abs(math.log10(lr) + 3) + 10.0 / step)  # lowest loss at 1e-3
    monkeypatch.setattr(probe_mod, "run_logged", fake)
    layout, ledger, said = recorded_data(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl"), []
    fake_replay.collapsed = {1e-3}
    settings = Settings(policies=["act"], probe_lrs=[1e-4, 1e-3], probe_steps=200, batch_size=16)
    out = probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    runs = out["runs"]["act"]
    assert runs["1e-3"]["loss_last_quarter"] < runs["1e-4"]["loss_last_quarter"] < runs["1e-5"]["loss_last_quarter"]
    assert out["best"] == {"act": "1e-4"}
    assert sorted((lr, step) for lr, step, _ in fake_replay.calls) == [(1e-5, 200), (1e-4, 200), (1e-3, 200)]
    assert all(allowed is None for *_, allowed in fake_replay.calls)  # no validation split: training episodes
    assert runs["1e-3"]["replay"]["beats_zero_motion"] is False and runs["1e-3"]["replay"]["on"].startswith("training")
    assert any(m.startswith("[probe] act lr 1e-3: score") and "not below zero motion's 0.1: not chosen" in m
               for m in said)
    table = "\n".join(probe_table(out))
    assert "| act | 200 | 1e-4 (chosen) |" in table and "0.2 / 0.1 (no better than zero motion)" in table
    assert not any((layout.root / "probe" / "act" / lr / "train").exists() for lr in runs)

    fake_replay.collapsed = {1e-5, 1e-4, 1e-3}
    for lr in ("1e-5", "1e-4", "1e-3"):
        (layout.root / "probe" / "act" / f"lr{lr}" / "result.json").unlink()
    said.clear()
    out = probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    assert "act" not in out["best"] and out["suggested_flags"] == []
    assert "[probe] act: no learning rate's model beat zero motion in the replay at 200 steps; probe longer " \
           "(--probe-steps) or at other rates" in said


def test_a_probe_cut_between_scoring_and_replay_only_replays(tmp_path, monkeypatch, fake_replay):
    fake = FakeTrain(lambda lr, step: 1.0 + 10.0 / step)
    monkeypatch.setattr(probe_mod, "run_logged", fake)
    layout, ledger = recorded_data(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl")
    settings = Settings(policies=["act"], probe_lrs=[1e-5], probe_steps=200, batch_size=16, val_episodes=3)

    def killed(*_a, **_k):
        raise KeyboardInterrupt("the study was killed during the replay")

    monkeypatch.setattr(probe_mod, "replay_actions", killed)
    with pytest.raises(KeyboardInterrupt):
        probe_mod.Prober(settings, layout, ledger, print).run_all()
    run = layout.root / "probe" / "act" / "lr1e-5"
    assert (run / "scored.json").is_file() and not (run / "result.json").exists() and (run / "train").is_dir()

    monkeypatch.setattr(probe_mod, "replay_actions", fake_replay)
    fake.calls.clear()
    out = probe_mod.Prober(settings, layout, ledger, print).run_all()
    assert fake.calls == []  # not trained again
    assert fake_replay.calls == [(1e-5, 200, {7, 8, 9})]  # the last 3 episodes of the task: held out of training
    assert out["runs"]["act"]["1e-5"]["replay"]["on"].startswith("validation")
    assert out["best"] == {"act": "1e-5"}
    assert not (run / "scored.json").exists() and not (run / "train").exists()


def test_a_probe_result_from_before_the_replay_is_judged_on_its_score(tmp_path, monkeypatch):
    fake = FakeTrain(lambda lr, step: abs(math.log10(lr) + 4) + 10.0 / step)
    monkeypatch.setattr(probe_mod, "run_logged", fake)
    layout, ledger, said = recorded_data(tmp_path / "wd"), Ledger(tmp_path / "ledger.jsonl"), []
    settings = Settings(policies=["act"], probe_lrs=[1e-4], probe_steps=200, batch_size=16)
    probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    path = layout.root / "probe" / "act" / "lr1e-4" / "result.json"
    older = json.loads(path.read_text())
    del older["replay"]
    path.write_text(json.dumps(older))
    out = probe_mod.Prober(settings, layout, ledger, said.append).run_all()
    assert out["best"] == {"act": "1e-4"}
    assert "[probe] act lr 1e-4: scored before runs were replayed (no replay); judged on its score alone" in said
