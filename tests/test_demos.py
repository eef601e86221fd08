"""Scripted-expert LIBERO demonstrations (`hiervla-demos`): schema, loading, replay, resume, training.

One real dataset (libero_spatial task 0, 2 episodes at 256x256) is generated once per module, in two
calls: the first is interrupted by a Ctrl-C after its first episode, the second resumes it. ~2-3 min.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO_ID = "local/hiervla_test_demos"
SUITE, TASK = "libero_spatial", 0

# HuggingFaceVLA/libero meta/info.json features (codebase v3.0), written out here on purpose rather
# than imported from the recorder, so a change to the recorder's schema fails this test.
PUBLIC_FEATURES = {
    "observation.images.image": {"dtype": "video", "shape": [256, 256, 3], "names": ["height", "width", "channel"]},
    "observation.images.image2": {"dtype": "video", "shape": [256, 256, 3], "names": ["height", "width", "channel"]},
    "observation.state": {"dtype": "float32", "shape": [8], "names": ["state"]},
    "action": {"dtype": "float32", "shape": [7], "names": ["actions"]},
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """(dataset root, summary of the interrupted run, summary of the resumed run)."""
    from lerobot_hiervla.libero import demos_cli

    root = tmp_path_factory.mktemp("demos") / "hiervla_test_demos"
    real = demos_cli.produce_episode
    calls = []

    def interrupt_second(job):  # Ctrl-C while the second episode is being simulated
        calls.append(job)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(job)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(demos_cli, "produce_episode", interrupt_second)
        with pytest.raises(KeyboardInterrupt):
            demos_cli.generate_demos(SUITE, [TASK], 2, root, repo_id=REPO_ID, seed=0, progress=False)
    first = json.loads((root / "meta" / "hiervla_demos.json").read_text())
    resumed = demos_cli.generate_demos(SUITE, [TASK], 2, root, repo_id=REPO_ID, seed=0, progress=False)
    return root, first, resumed


@pytest.mark.sim
def test_resume_keeps_saved_episodes_and_adds_the_rest(demos):
    root, first, resumed = demos
    assert len(first["episodes"]) == 1  # the interrupted run kept its saved episode
    assert resumed["saved"] == 1 and resumed["total_episodes"] == 2
    meta = json.loads((root / "meta" / "hiervla_demos.json").read_text())
    assert meta["episodes"][0] == first["episodes"][0]
    assert [e["episode_index"] for e in meta["episodes"]] == [0, 1]
    assert len({e["init_state_index"] for e in meta["episodes"]}) == 2
    for e in meta["episodes"]:
        assert {"episode_index", "suite", "task_id", "init_state_index", "seed", "attempts"} <= set(e)
        assert e["suite"] == SUITE and e["task_id"] == TASK and e["attempts"] >= 1
    assert not list(root.parent.glob(".*staging*"))  # staged arrays are cleaned up


@pytest.mark.sim
def test_schema_equals_public_libero_dataset(demos):
    root, _, _ = demos
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 20
    got = {k: {f: v.get(f) for f in ("dtype", "shape", "names")} for k, v in info["features"].items()}
    assert got == PUBLIC_FEATURES
    for key in ("observation.images.image", "observation.images.image2"):
        vinfo = info["features"][key]["info"]
        assert (vinfo["video.height"], vinfo["video.width"], vinfo["video.fps"]) == (256, 256, 20)


@pytest.mark.sim
def test_lerobot_dataset_loads(demos):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_hiervla.libero.recorder import TaskEnv

    root, _, _ = demos
    ds = LeRobotDataset(REPO_ID, root=root)
    assert ds.meta.total_episodes == 2 and ds.fps == 20
    item = ds[len(ds) - 1]
    assert item["observation.images.image"].shape == (3, 256, 256)
    assert item["observation.images.image2"].shape == (3, 256, 256)
    assert item["observation.state"].shape == (8,) and item["action"].shape == (7,)
    assert item["action"].abs().max() <= 1.0
    task = json.loads((root / "meta" / "hiervla_demos.json").read_text())["episodes"][0]["task"]
    assert item["task"] == task == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    # Gripper: -1 open at the start, +1 (closed) while carrying; the state's fingers are open at t=0.
    actions = torch.stack([ds[i]["action"] for i in range(ds.meta.episodes[0]["length"])])
    assert actions[0, 6] == -1.0 and (actions[:, 6] == 1.0).any()
    assert ds[0]["observation.state"][6] > 0.03
    # Frame 0 is the render of the recorded init state, rotated 180 deg like the public data.
    meta0 = json.loads((root / "meta" / "hiervla_demos.json").read_text())["episodes"][0]
    tenv = TaskEnv(SUITE, TASK, cameras=True)
    try:
        raw = tenv.reset(meta0["init_state_index"], seed=meta0["seed"])["agentview_image"].astype(np.float32)
    finally:
        tenv.close()
    stored = ds[0]["observation.images.image"].permute(1, 2, 0).numpy() * 255.0
    err_rotated = np.abs(stored - raw[::-1, ::-1]).mean()
    err_raw = np.abs(stored - raw).mean()
    assert err_rotated < 8.0 and err_rotated < 0.5 * err_raw, (err_rotated, err_raw)


@pytest.mark.sim
def test_replay_of_saved_actions_succeeds(demos):
    import pandas as pd

    from lerobot_hiervla.libero.recorder import TaskEnv, replay, state_from_obs

    root, _, _ = demos
    meta = json.loads((root / "meta" / "hiervla_demos.json").read_text())["episodes"][1]
    frames = pd.concat([pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet"))])
    ep = frames[frames["episode_index"] == meta["episode_index"]].sort_values("frame_index")
    actions = np.stack(ep["action"].to_numpy()).astype(np.float32)
    states = np.stack(ep["observation.state"].to_numpy()).astype(np.float32)
    tenv = TaskEnv(SUITE, TASK, cameras=False)  # cameras do not touch physics
    try:
        assert replay(tenv, meta["init_state_index"], actions, seed=meta["seed"])
        # Deterministic: the replayed states are the recorded ones.
        obs = tenv.reset(meta["init_state_index"], seed=meta["seed"])
        for t in range(len(actions)):
            np.testing.assert_allclose(state_from_obs(obs), states[t], atol=1e-5)
            obs, *_ = tenv.env.step(actions[t])
    finally:
        tenv.close()


@pytest.mark.sim
@pytest.mark.slow
def test_lerobot_train_one_step_on_demos(demos, tmp_path):
    pytest.importorskip("lerobot_hiervla.configuration_hiervla")
    from lerobot_hiervla.vlm_factory import build_tiny_vlm

    root, _, _ = demos
    vlm = build_tiny_vlm(tmp_path / "vlm")
    exe = Path(sys.executable).with_name("lerobot-train")
    cmd = [str(exe) if exe.exists() else "lerobot-train", "--policy.type=hiervla",
           f"--policy.vlm_model_name={vlm}", "--policy.push_to_hub=false", "--policy.device=cpu",
           f"--dataset.repo_id={REPO_ID}", f"--dataset.root={root}", "--steps=1", "--batch_size=2",
           "--num_workers=0", "--save_checkpoint=false", "--log_freq=1",
           "--wandb.enable=false", f"--output_dir={tmp_path / 'train'}"]
    try:  # the tests' tiny sizes, when the lead's helper is there
        from helpers import TINY
    except ImportError:
        TINY = {}
    cmd += [f"--policy.{k}={v}" for k, v in TINY.items() if k not in ("device",)]
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def test_demo_writer_resumes_without_simulator(tmp_path):
    """DemoWriter alone (fake arrays): finalized episodes survive a new writer; the json tracks them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_hiervla.libero.recorder import DemoWriter

    def fake(T, v):
        return {"action": np.full((T, 7), v, np.float32), "observation.state": np.zeros((T, 8), np.float32),
                "observation.images.image": np.zeros((T, 256, 256, 3), np.uint8),
                "observation.images.image2": np.zeros((T, 256, 256, 3), np.uint8)}

    root = tmp_path / "ds"
    DemoWriter(root, "local/fake").add(fake(5, 0.1), "a", {"suite": "s", "task_id": 0, "init_state_index": 0})
    w = DemoWriter(root, "local/fake")
    assert w.done_keys() == {("s", 0, 0)}
    w.add(fake(4, 0.2), "b", {"suite": "s", "task_id": 1, "init_state_index": 3})
    ds = LeRobotDataset("local/fake", root=root)
    assert ds.meta.total_episodes == 2 and len(ds) == 9
    assert float(ds[6]["action"][0]) == pytest.approx(0.2)


@pytest.mark.parametrize(
    "argv, needle",
    [(["--suite", "libero_nope", "--task-ids", "0", "--out", "x"], "libero_spatial"),
     (["--suite", "libero_spatial", "--task-ids", "10", "--out", "x"], "0..9")],
)
def test_cli_rejects_unknown_suite_and_task(argv, needle, capsys):
    from lerobot_hiervla.libero.demos_cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and needle in capsys.readouterr().err
