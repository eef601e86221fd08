"""The real CLIs: lerobot-train (stage 1, stage 2) and lerobot-eval on a LIBERO env, in subprocesses."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
TINY_FLAGS = [
    "--policy.num_vlm_layers=2", "--policy.skill_dim=16", "--policy.skill_encoder_dim=32",
    "--policy.skill_encoder_heads=4", "--policy.low_level_dim=32", "--policy.low_level_layers=1",
    "--policy.low_level_heads=2", "--policy.wrist_image_size=32", "--policy.tokenizer_max_length=16",
    "--policy.skill_horizon=4", "--policy.chunk_size=4", "--policy.device=cpu",
]


def run(cmd, env=None, timeout=900):
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL,
                         env={**os.environ, **(env or {})})
    assert out.returncode == 0, f"{' '.join(map(str, cmd))}\n{(out.stdout + out.stderr)[-4000:]}"
    return out.stdout + out.stderr


def train(stage, tiny_vlm, tiny_dataset, out_dir, extra=()):
    log = run([BIN / "lerobot-train", "--policy.type=hiervla", f"--policy.stage={stage}",
               f"--policy.vlm_model_name={tiny_vlm}", *TINY_FLAGS, *extra,
               f"--dataset.repo_id={tiny_dataset.repo_id}", f"--dataset.root={tiny_dataset.root}",
               "--steps=3", "--batch_size=4", "--log_freq=1", "--save_freq=3", "--num_workers=0",
               "--wandb.enable=false", f"--output_dir={out_dir}"])
    ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "policy_preprocessor.json").is_file()
    return ckpt, log


@pytest.mark.slow
@pytest.mark.sim
def test_train_both_stages_then_eval_on_libero(tiny_vlm, tiny_dataset, tmp_path):
    s1, log1 = train("skill", tiny_vlm, tiny_dataset, tmp_path / "s1")
    assert "snn_loss:" in log1 and "waypoint_pose_loss:" in log1  # every component reaches the log
    s2, log2 = train("control", tiny_vlm, tiny_dataset, tmp_path / "s2", [f"--policy.skill_checkpoint={s1}"])
    assert "flow_loss:" in log2
    assert json.loads((s2 / "config.json").read_text())["stage"] == "control"
    stats = tmp_path / "stats.json"
    from lerobot_hiervla import CONFIGS_DIR

    # The shipped eval config (renders at the data's 256 x 256), with the README's kind of overrides.
    log3 = run([BIN / "lerobot-eval", f"--config_path={CONFIGS_DIR / 'hiervla_libero_eval.json'}",
                f"--policy.path={s2}", "--policy.device=cpu", "--env.task_ids=[0]", "--env.episode_length=10",
                "--eval.n_episodes=1", f"--output_dir={tmp_path / 'eval'}"],
               env={"HIERVLA_STATS_PATH": str(stats)})
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and "pc_success" in info["overall"], log3[-2000:]
    episode = json.loads(stats.read_text())["episodes"][-1]
    assert episode["steps"] == 10
    assert episode["vlm_calls"] == 3  # ceil(10 / skill_horizon=4)
    assert episode["low_level_calls"] == 10  # n_action_steps = 1

    # Two LIBERO tasks in parallel threads sharing one policy object, then one after the other: each task
    # is its own episode with its own counters (a shared episode state would merge them into one).
    for parallel in (2, 1):
        stats = tmp_path / f"stats_{parallel}.json"
        run([BIN / "lerobot-eval", f"--config_path={CONFIGS_DIR / 'hiervla_libero_eval.json'}",
             f"--policy.path={s2}", "--policy.device=cpu", "--env.task_ids=[0,1]", "--env.episode_length=23",
             f"--env.max_parallel_tasks={parallel}", "--eval.n_episodes=1", f"--output_dir={tmp_path / f'eval_{parallel}'}"],
            env={"HIERVLA_STATS_PATH": str(stats)})
        episodes = json.loads(stats.read_text())["episodes"]
        assert [(e["steps"], e["vlm_calls"], e["low_level_calls"]) for e in episodes] == [(23, 6, 23)] * 2, episodes


def test_push_to_hub_uploads_weights_config_and_card(tiny_vlm, tiny_dataset, tmp_path, monkeypatch):
    """The hub is unreachable here: capture what LeRobot's push would upload instead of sending it."""
    from types import SimpleNamespace

    from helpers import make_tiny_policy, tiny_config
    from huggingface_hub import HfApi, ModelCard

    uploaded = {}

    def fake_upload_folder(self, *, folder_path, allow_patterns, **kw):
        uploaded["files"] = sorted(p.name for p in Path(folder_path).iterdir())
        uploaded["card"] = (Path(folder_path) / "README.md").read_text()
        uploaded["patterns"] = allow_patterns
        return SimpleNamespace(repo_url=SimpleNamespace(url="https://example.invalid/me/hiervla"))

    monkeypatch.setattr(HfApi, "create_repo", lambda self, repo_id, **kw: SimpleNamespace(repo_id=repo_id))
    monkeypatch.setattr(HfApi, "upload_folder", fake_upload_folder)
    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)
    cfg = tiny_config(tiny_vlm, repo_id="me/hiervla", push_to_hub=True)
    policy = make_tiny_policy(cfg, tiny_dataset)
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    train_cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id=tiny_dataset.repo_id, root=str(tiny_dataset.root)),
                                    policy=cfg, output_dir=tmp_path / "out", steps=3)
    policy.push_model_to_hub(train_cfg, dataset_meta=tiny_dataset.meta)
    assert {"config.json", "model.safetensors", "README.md", "train_config.json"} <= set(uploaded["files"])
    assert "lerobot-eval --policy.path=me/hiervla" in uploaded["card"]
    assert "*.safetensors" in uploaded["patterns"] and "*.json" in uploaded["patterns"]


def _fails(cmd) -> str:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert out.returncode != 0, out.stdout[-2000:]
    return out.stdout + out.stderr


@pytest.mark.slow
def test_bad_command_line_values_reach_the_user_as_our_message(tiny_vlm, tiny_dataset, tmp_path):
    base = [BIN / "lerobot-train", "--policy.type=hiervla", *TINY_FLAGS, f"--dataset.repo_id={tiny_dataset.repo_id}",
            f"--dataset.root={tiny_dataset.root}", "--steps=1", "--wandb.enable=false"]
    log = _fails([*base, f"--policy.vlm_model_name={tiny_vlm}", "--policy.skill_horizon=0",
                  f"--output_dir={tmp_path / 'a'}"])
    assert "skill_horizon=0 must be >= 1" in log, log[-3000:]
    log = _fails([*base, "--policy.vlm_model_name=/nonexistent/vlm", f"--output_dir={tmp_path / 'b'}"])
    assert "vlm_model_name='/nonexistent/vlm': no such file" in log, log[-3000:]
    for missing in ("/nonexistent/ckpt", "outputs/nope/checkpoints/last/pretrained_model", "ckpt"):
        log = _fails([*base, f"--policy.vlm_model_name={tiny_vlm}", "--policy.stage=control",
                      f"--policy.skill_checkpoint={missing}", f"--output_dir={tmp_path / 'c'}"])
        assert f"skill_checkpoint={missing!r}: no such file" in log, log[-3000:]
        assert "connect" not in log.lower().split("skill_checkpoint=")[-1], log[-3000:]  # no hub lookup


def _train_log_losses(log: str) -> dict[int, float]:
    import re

    return {int(s): float(v) for s, v in re.findall(r"step:(\d+)\S* .*?\bloss:([0-9.]+)", log)}


def _step_of(out_dir) -> int:
    state = out_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"]


@pytest.mark.slow
def test_resume_of_each_stage_continues_step_optimizer_and_cache(tiny_vlm, tiny_dataset, tmp_path):
    """N steps straight vs N/2 then `--resume=true` to N: the same step count, close losses; stage 2's
    resumed run reuses the skill cache the first half built."""
    cache = tmp_path / "cache"
    s1 = None
    for stage in ("skill", "control"):
        # Stage 2 with a weight average: lerobot-train moves it every step, and a resume continues it.
        extra = [f"--policy.skill_cache_dir={cache}"] + (
            [f"--policy.skill_checkpoint={s1}", "--policy.ema_decay=0.9"] if s1 else [])
        common = [BIN / "lerobot-train", "--policy.type=hiervla", f"--policy.stage={stage}",
                  f"--policy.vlm_model_name={tiny_vlm}", *TINY_FLAGS, *extra, f"--dataset.repo_id={tiny_dataset.repo_id}",
                  f"--dataset.root={tiny_dataset.root}", "--batch_size=8", "--log_freq=1", "--save_freq=3",
                  "--num_workers=0", "--wandb.enable=false", "--seed=1"]
        straight = run([*common, "--steps=6", f"--output_dir={tmp_path / stage / 'straight'}"])
        half = tmp_path / stage / "resumed"
        run([*common, "--steps=3", f"--output_dir={half}"])
        assert _step_of(half) == 3
        resumed = run([BIN / "lerobot-train", "--resume=true", "--steps=6",
                       f"--config_path={half / 'checkpoints' / 'last' / 'pretrained_model' / 'train_config.json'}"])
        assert _step_of(half) == _step_of(tmp_path / stage / "straight") == 6
        a, b = _train_log_losses(straight), _train_log_losses(resumed)
        assert set(b) == {4, 5, 6}, b  # it went on from step 3, not from 0
        mean_a, mean_b = sum(a[s] for s in b) / 3, sum(b.values()) / 3
        assert abs(mean_a - mean_b) < 0.3 * mean_a, (a, b)
        if stage == "control":
            assert "skill cache: reusing" in resumed and len(list(cache.glob("*.safetensors"))) == 1
            from safetensors.torch import load_file

            for run_dir in (half, tmp_path / stage / "straight"):
                weights = load_file(str(run_dir / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
                assert int(weights["weight_average.updates"]) == 6, run_dir
        s1 = tmp_path / stage / "straight" / "checkpoints" / "last" / "pretrained_model"
