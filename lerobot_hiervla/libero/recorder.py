"""LIBERO env reset/replay helpers, expert roll-outs, and LeRobot v3.0 dataset writing with resume.

Reset is exactly LeRobot's `LiberoEnv.reset` (lerobot/envs/libero.py): `env.seed(seed)`, `env.reset()`,
`env.set_init_state(init_states[i])`, then `NUM_SETTLE_STEPS` no-op steps `[0,0,0,0,0,0,-1]`, then
`use_delta=True` on the controller. The env is built with the same `OffScreenRenderEnv` arguments
(control_freq 20, hard reset). Cameras never touch physics, so a camera-less env (`cameras=False`)
follows the same trajectory and is used to measure the expert fast.

Recorded frame t holds the observation *before* action t. Images are rotated 180 deg (`img[::-1, ::-1]`),
as in HuggingFaceVLA/libero; state is the 8-d vector of LeRobot's `LiberoProcessorStep`.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_hiervla.atomic_io import atomic_write_text

FPS = 20  # LIBERO's control rate (control_freq); also the dataset fps
NUM_SETTLE_STEPS = 10  # LiberoEnv.num_steps_wait
IMAGE_SIZE = 256
DUMMY_ACTION = [0, 0, 0, 0, 0, 0, -1]
MAX_STEPS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
CAMERAS = {"agentview_image": "observation.images.image", "robot0_eye_in_hand_image": "observation.images.image2"}
META_FILE = "hiervla_demos.json"

# The public HuggingFaceVLA/libero feature spec (meta/info.json), less LeRobot's default columns.
# Its names for state/action are the single labels "state" / "actions" (inherited from the
# physical-intelligence/libero conversion); keeping them makes `features` compare equal.
def libero_features(image_size: int = IMAGE_SIZE) -> dict:
    """The feature spec at a given square camera size (256 = the public dataset's)."""
    video = {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channel"]}
    return {
        "observation.images.image": dict(video),
        "observation.images.image2": dict(video),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": ["state"]},
        "action": {"dtype": "float32", "shape": (7,), "names": ["actions"]},
    }


LIBERO_FEATURES = libero_features(IMAGE_SIZE)


# ----------------------------------------------------------------------------- libero set-up
def setup_libero() -> None:
    """Fail early, naming the set-up command, when `import libero` would prompt or miss its assets."""
    from lerobot_hiervla.libero.offline import require_libero_config

    require_libero_config()


def get_suite(name: str):
    setup_libero()
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if name not in suites:
        raise ValueError(f"unknown suite '{name}'; valid: {', '.join(sorted(suites))}")
    return suites[name]()


def quat2axisangle(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis-angle (3,), the same formula as LiberoProcessorStep."""
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(max(1.0 - w * w, 0.0))
    if den <= 1e-10:
        return np.zeros(3)
    return np.asarray(q[:3]) / den * (2.0 * np.arccos(w))


def state_from_obs(raw_obs: dict) -> np.ndarray:
    """observation.state float32 (8,): EEF pos (m), EEF axis-angle (rad), 2 gripper finger qpos (m)."""
    return np.concatenate(
        [raw_obs["robot0_eef_pos"], quat2axisangle(raw_obs["robot0_eef_quat"]), raw_obs["robot0_gripper_qpos"]]
    ).astype(np.float32)


class TaskEnv:
    """One LIBERO task's simulator, built like LiberoEnv's, with LiberoEnv's reset."""

    def __init__(self, suite_name: str, task_id: int, cameras: bool = True, image_size: int = IMAGE_SIZE):
        suite = get_suite(suite_name)
        if not 0 <= task_id < suite.n_tasks:
            raise ValueError(f"task id {task_id} out of range for {suite_name}: valid 0..{suite.n_tasks - 1}")
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv
        import torch

        task = suite.get_task(task_id)
        self.suite_name, self.task_id, self.cameras = suite_name, task_id, cameras
        self.description = task.language
        self.max_steps = MAX_STEPS.get(suite_name, 500)
        init_path = Path(get_libero_path("init_states")) / task.problem_folder / Path(task.init_states_file).name
        self.init_states = torch.load(init_path, weights_only=False)  # (N, state_dim) float64
        bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
        kwargs = dict(bddl_file_name=bddl, camera_heights=image_size, camera_widths=image_size, control_freq=FPS,
                      hard_reset=True)
        if not cameras:
            kwargs.update(use_camera_obs=False, has_offscreen_renderer=False)
        self.env = OffScreenRenderEnv(**kwargs)
        self.env.reset()  # LiberoEnv._ensure_env does one reset at creation too

    @property
    def sim_env(self):
        """The robosuite env (what the expert reads)."""
        return self.env.env

    def reset(self, init_state_index: int, seed: int | None = None) -> dict:
        env = self.env
        env.seed(seed)
        env.reset()
        obs = env.set_init_state(self.init_states[init_state_index % len(self.init_states)])
        for _ in range(NUM_SETTLE_STEPS):
            obs, _, _, _ = env.step(DUMMY_ACTION)
        for robot in env.robots:
            robot.controller.use_delta = True
        return obs

    def close(self) -> None:
        try:
            self.env.close()
        except Exception:  # LIBERO's close deletes attributes; a second close is harmless
            pass


@dataclass
class Episode:
    """One roll-out. actions (T, 7) float32, states (T, 8) float32, frames key -> (T, H, W, 3) uint8."""

    success: bool
    actions: np.ndarray
    states: np.ndarray
    frames: dict = field(default_factory=dict)
    steps: int = 0
    sim_seconds: float = 0.0
    reason: str = ""
    log: list = field(default_factory=list)  # expert's (phase, steps) pairs


def rollout(tenv: TaskEnv, init_state_index: int, seed: int, record: bool = False) -> Episode:
    """Reset to an init state and run the scripted expert until its plan ends (or max steps).

    Success is `check_success()` at the end of the plan, so saved episodes include release and retreat.
    """
    from lerobot_hiervla.libero.expert import ScriptedExpert

    obs = tenv.reset(init_state_index, seed=seed)
    expert = ScriptedExpert(tenv.sim_env, seed=seed)
    if not expert.supported:
        return Episode(False, np.zeros((0, 7), np.float32), np.zeros((0, 8), np.float32),
                       reason=f"unsupported predicates {expert.unsupported}")
    actions, states, frames = [], [], {k: [] for k in CAMERAS} if record else {}
    t0 = time.perf_counter()
    success, reason = False, "max steps"
    for _ in range(tenv.max_steps):
        states.append(state_from_obs(obs))
        if record:
            for cam in CAMERAS:
                frames[cam].append(obs[cam][::-1, ::-1].copy())
        a = expert.act()
        actions.append(a)
        obs, _, _, _ = tenv.env.step(a)  # the exact float32 values we store
        if expert.done:
            success = bool(tenv.env.check_success())
            reason = "" if success else "plan finished without success"
            break
    dt = time.perf_counter() - t0
    ep = Episode(success, np.stack(actions), np.stack(states),
                 {CAMERAS[k]: np.stack(v) for k, v in frames.items()}, len(actions), dt, reason, list(expert.log))
    return ep


def replay(tenv: TaskEnv, init_state_index: int, actions: np.ndarray, seed: int | None = None) -> bool:
    """Replay stored actions (T, 7) float32 from an init state; True when the task succeeds at the end."""
    tenv.reset(init_state_index, seed=seed)
    for a in np.asarray(actions, dtype=np.float32):
        tenv.env.step(a)
    return bool(tenv.env.check_success())


# ----------------------------------------------------------------------------- dataset writing
class DemoWriter:
    """A LeRobot v3.0 dataset at `root`, plus `meta/hiervla_demos.json`, safe to interrupt and resume.

    Each saved episode is finalized at once (parquet footers written, writer closed) and recorded in
    the json afterwards, so a crash or Ctrl-C never loses an episode that was already saved. A
    'pending' entry written before saving lets a resumed run tell whether the last save completed.
    """

    def __init__(self, root: str | Path, repo_id: str = "local/hiervla_demos", image_size: int = IMAGE_SIZE):
        self.root, self.repo_id = Path(root), repo_id
        self.features = libero_features(image_size)
        self.meta_path = self.root / "meta" / META_FILE
        self.ds = None
        self.meta = {"episodes": [], "failures": [], "pending": None}
        if (self.root / "meta" / "info.json").exists():
            from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

            info = LeRobotDatasetMetadata(repo_id, self.root)
            if self.meta_path.exists():
                self.meta = json.loads(self.meta_path.read_text())
            pend = self.meta.get("pending")
            if pend is not None and info.total_episodes == pend["episode_index"] + 1:
                self.meta["episodes"].append(pend)  # the save finished; only the json update was lost
            self.meta["pending"] = None
            if info.total_episodes != len(self.meta["episodes"]):
                raise RuntimeError(
                    f"{self.root}: dataset has {info.total_episodes} episodes but {self.meta_path.name} lists "
                    f"{len(self.meta['episodes'])}; the folder was changed by something else - use a new --out."
                )
            self._check_features(info.features)
            self._write_meta()

    def _check_features(self, features: dict) -> None:
        for k, spec in self.features.items():
            if k not in features or tuple(features[k]["shape"]) != tuple(spec["shape"]):
                got = tuple(features[k]["shape"]) if k in features else None
                raise RuntimeError(
                    f"{self.root}: existing dataset's feature {k} has shape {got}, this run records "
                    f"{tuple(spec['shape'])}; resume with the same --image-size or choose another --out."
                )

    def done_keys(self) -> set[tuple]:
        return {(e["suite"], e["task_id"], e["init_state_index"]) for e in self.meta["episodes"]}

    def failed_keys(self) -> set[tuple]:
        return {(e["suite"], e["task_id"], e["init_state_index"]) for e in self.meta["failures"]}

    def _open(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if (self.root / "meta" / "info.json").exists():
            return LeRobotDataset.resume(self.repo_id, root=self.root)
        if self.root.exists() and any(self.root.iterdir()):
            raise RuntimeError(f"{self.root} exists and is not a LeRobot dataset; choose another --out")
        if self.root.exists():
            self.root.rmdir()  # LeRobotDataset.create wants to make the folder itself
        return LeRobotDataset.create(self.repo_id, fps=FPS, root=self.root, features=self.features,
                                     robot_type="panda", use_videos=True)

    def add(self, ep_arrays: dict, task: str, info: dict) -> int:
        """Save one episode. ep_arrays: action (T,7), observation.state (T,8), image keys (T,H,W,3) uint8."""
        ds = self._open()
        index = len(self.meta["episodes"])
        entry = {"episode_index": index, **info}
        self.meta["pending"] = entry
        self._write_meta()
        T = len(ep_arrays["action"])
        for t in range(T):
            ds.add_frame({k: ep_arrays[k][t] for k in self.features} | {"task": task})
        ds.save_episode()
        ds.finalize()
        self.meta["episodes"].append(entry)
        self.meta["pending"] = None
        self._write_meta()
        return index

    def add_failure(self, info: dict) -> None:
        self.meta["failures"].append(info)
        if (self.root / "meta").is_dir():
            self._write_meta()

    def _write_meta(self) -> None:
        self.meta_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.meta_path, json.dumps(self.meta, indent=1))
