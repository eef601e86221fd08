"""The training objective trains what it says: similarity, rotations, k, schedule, normalisation, subsets,
eval image size, and behaviour (losses fall, the skill space orders futures, waypoints steer actions)."""

import math

import numpy as np
import pytest
import torch
from helpers import make_tiny_policy, preprocess, tiny_config, train_batch

from lerobot_hiervla.configuration_hiervla import HierVLAConfig
from lerobot_hiervla.future_states import StateTable


# ---------------------------------------------------------------------------- 1. resting futures
def test_a_resting_sample_is_no_perfect_neighbour_of_a_moving_one(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm, stage="skill")
    policy = make_tiny_policy(cfg, tiny_dataset)
    # 29 / 59: last frames of episodes 0 / 1 (no valid future step: the robot rests); 31: episode 1 moving.
    w = policy.future_similarity(torch.tensor([29, 31, 59]))
    assert w[0, 1] < 0.3, w  # resting vs moving: dissimilar
    assert w[0, 2] > 0.95, w  # resting vs resting: alike
    _, logs = policy.forward(train_batch(cfg, tiny_dataset, [29, 31]))
    assert logs["traj_similarity_mean"] < 0.3, logs


# ---------------------------------------------------------------------------- 2. rotations
def _flipped(axis_angle: np.ndarray) -> np.ndarray:
    """The other axis-angle vector of the same orientation: a sign-flipped quaternion gives -axis, 2pi - angle."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    return -axis_angle / angle * (2 * np.pi - angle)


def test_an_axis_angle_flip_changes_nothing_the_losses_see(tiny_vlm, tiny_dataset):
    """Two copies of one top-down episode (angle crossing pi), the second with every other frame written in
    the flipped form a quaternion sign flip produces: similarity, targets, history and z inputs agree."""
    policy = make_tiny_policy(tiny_config(tiny_vlm, stage="skill"), tiny_dataset)
    t = np.arange(30)
    axis = np.stack([np.cos(0.01 * t), np.sin(0.01 * t), 0.05 * np.ones(30)], -1)
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    aa = axis * (np.pi - 0.03 + 0.002 * t)[:, None]  # 3.11 .. 3.17 rad, as in our demos
    pos = np.stack([0.01 * t, np.zeros(30), 1.0 - 0.005 * t], -1)
    grip = np.full((30, 2), 0.04)
    a = np.concatenate([pos, aa, grip], -1).astype(np.float32)
    b = a.copy()
    b[1::2, 3:6] = _flipped(a[1::2, 3:6])
    assert np.abs(b[1:, 3:6] - b[:-1, 3:6]).max() > 6.0  # the raw representation jumps by ~2 pi
    table = StateTable(np.arange(60), np.repeat([0, 1], 30), np.concatenate([a, b]), {0: (0, 29), 1: (30, 59)})
    policy._state_table, policy._displacement_scale = table, None
    idx = torch.tensor([4, 34])  # the same frame of both copies
    w = policy.future_similarity(idx)
    assert w[0, 1] > 0.999, w
    q = torch.tensor(policy.config.waypoint_query_times)
    for offsets in (q, torch.arange(-2, 1)):  # waypoint targets; EEF history
        got, _ = policy._lookup(idx, offsets)
        torch.testing.assert_close(got[0], got[1], atol=1e-5, rtol=0)
    fa = policy.state_features(torch.from_numpy(a))
    fb = policy.state_features(torch.from_numpy(b))
    torch.testing.assert_close(fa, fb, atol=1e-5, rtol=0)  # what z, the decoder and the low level get
    assert (fa[1:] - fa[:-1]).abs().max() < 0.5  # and it moves smoothly


# ---------------------------------------------------------------------------- 3. k at training
def test_stage2_trains_the_low_level_at_every_k_of_the_horizon(tiny_vlm, tiny_dataset, stage1_checkpoint):
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint))
    policy = make_tiny_policy(cfg, tiny_dataset)
    torch.manual_seed(0)
    ks = policy.sample_control_k(torch.full((400,), 20))  # deep inside episode 0
    assert set(ks.tolist()) == set(range(cfg.skill_horizon))
    ks = policy.sample_control_k(torch.full((400,), 32))  # 2 frames into episode 1: t0 stays in it
    assert set(ks.tolist()) == {0, 1, 2}


def test_modes_that_cannot_train_every_k_are_refused_with_the_way_out():
    with pytest.raises(ValueError, match=r"stage='joint' with skill_horizon=10.*stage=control"):
        HierVLAConfig(stage="joint")
    HierVLAConfig(stage="joint", skill_horizon=1)  # k is always 0 there: allowed
    with pytest.raises(ValueError, match="use_skill_cache=true"):
        HierVLAConfig(stage="control", skill_checkpoint="x", use_skill_cache=False)


# ---------------------------------------------------------------------------- 4. LR schedule
def _lr_curve(scheduler_cfg, steps: int):
    param = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([param], lr=scheduler_cfg.peak_lr)
    sched = scheduler_cfg.build(opt, num_training_steps=steps)
    return lambda step: sched.lr_lambdas[0](step) * scheduler_cfg.peak_lr


def test_cosine_schedule_follows_the_runs_steps():
    cfg = HierVLAConfig(stage="control", skill_checkpoint="x")
    lr = _lr_curve(cfg.get_scheduler_preset(), 60_000)
    assert lr(30_000) == pytest.approx((cfg.stage_lr + cfg.scheduler_decay_lr) / 2, rel=0.02)  # mid-decay
    assert lr(45_000) > 5 * cfg.scheduler_decay_lr  # still learning at 3/4 of the run
    assert lr(60_000) == pytest.approx(cfg.scheduler_decay_lr, rel=1e-3)
    short = _lr_curve(cfg.get_scheduler_preset(), 1_000)  # warm-up capped at a tenth of the run
    assert short(100) > 0.95 * cfg.stage_lr and short(50) < 0.6 * cfg.stage_lr
    fixed = _lr_curve(HierVLAConfig(scheduler_decay_steps=30_000).get_scheduler_preset(), 60_000)
    assert fixed(45_000) == pytest.approx(HierVLAConfig().scheduler_decay_lr, rel=1e-3)  # set by the user


@pytest.mark.parametrize("name", ["hiervla_libero_skill.json", "hiervla_libero_control.json"])
def test_shipped_training_configs_decay_over_their_own_steps(name, tmp_path, monkeypatch):
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_hiervla import CONFIGS_DIR

    monkeypatch.chdir(tmp_path)
    cfg = draccus.parse(TrainPipelineConfig, config_path=str(CONFIGS_DIR / name), args=[])
    cfg.validate()
    lr = _lr_curve(cfg.scheduler, cfg.steps)
    assert lr(int(0.75 * cfg.steps)) > 5 * cfg.policy.scheduler_decay_lr
    assert lr(cfg.steps) == pytest.approx(cfg.policy.scheduler_decay_lr, rel=1e-3)


# ---------------------------------------------------------------------------- 5. normalisation
def test_state_normalisation_other_than_the_policys_own_is_refused():
    from lerobot.configs import NormalizationMode

    mapping = {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD,
               "ACTION": NormalizationMode.MEAN_STD}
    with pytest.raises(ValueError, match=r"normalization_mapping\['STATE'\]='MEAN_STD'.*IDENTITY"):
        HierVLAConfig(normalization_mapping=mapping)


def test_loss_states_and_inference_states_agree_whatever_the_dataset_stats(tiny_vlm, tiny_dataset):
    """Fine-tuning on a dataset with other statistics: the current state in the losses (table lookup) and
    the one select_action builds from the preprocessed batch are the same features."""
    cfg = tiny_config(tiny_vlm, stage="skill")
    policy = make_tiny_policy(cfg, tiny_dataset)
    other = {k: dict(v) for k, v in tiny_dataset.meta.stats.items()}
    other["observation.state"] = {k: np.asarray(v) * 3 + 1 for k, v in other["observation.state"].items()}
    from lerobot_hiervla.processor_hiervla import make_hiervla_pre_post_processors

    pre, _ = make_hiervla_pre_post_processors(cfg, other)
    frames = [3, 40, 77]
    batch = pre(torch.utils.data.default_collate([tiny_dataset[i] for i in frames]))
    in_loss, _ = policy._lookup(batch["index"], torch.zeros(1, dtype=torch.long))
    torch.testing.assert_close(in_loss[:, 0], policy.state_features(batch["observation.state"]))


# ---------------------------------------------------------------------------- 6. subsets of episodes
def test_training_on_a_subset_of_episodes_with_only_their_files(tiny_vlm, tmp_path, stage1_checkpoint):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy

    from lerobot_hiervla.synthetic import make_synthetic_libero_dataset

    full = make_synthetic_libero_dataset(tmp_path / "split", data_files_size_in_mb=1e-6)
    for ep in (0, 2):  # as a hub download of episodes [1, 3] leaves them: no files of 0 and 2
        (full.root / full.meta.get_data_file_path(ep)).unlink()
    cfg = tiny_config(tiny_vlm, stage="skill")
    sub = LeRobotDataset(full.repo_id, root=full.root, episodes=[1, 3],
                         delta_timestamps=resolve_delta_timestamps(cfg, full.meta))
    policy = make_policy(cfg, ds_meta=sub.meta)
    assert policy.state_table().episodes == [1, 3]
    items = [sub[i] for i in (0, 10, 35, 59)]  # global indices 30, 40, 95, 119
    batch = preprocess(cfg, full, torch.utils.data.default_collate(items))
    assert batch["index"].tolist() == [30, 40, 95, 119]
    loss, logs = policy.forward(batch)
    assert math.isfinite(logs["snn_loss"]) and math.isfinite(logs["waypoint_pose_loss"])
    states, _ = policy.state_table().gather(batch["index"], torch.tensor([0, 2]))
    for b, i in enumerate((0, 10, 35, 59)):
        torch.testing.assert_close(states[b, 0], sub[i]["observation.state"])
    with pytest.raises(IndexError, match="episode 0"):
        policy.state_table().rows(torch.tensor([5]))
    # Stage 2's skill cache covers exactly the frames on disk.
    cfg2 = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                       skill_cache_dir=str(tmp_path / "cache"))
    control = make_policy(cfg2, ds_meta=sub.meta)
    _, logs = control.forward(preprocess(cfg2, full, torch.utils.data.default_collate(items)))
    assert control._skill_cache.z.shape[0] == 60 and math.isfinite(logs["flow_loss"])


# ---------------------------------------------------------------------------- 7. eval image size
def test_eval_config_renders_at_the_training_data_size():
    """LeRobot's LIBERO env renders 360 x 360 unless told; the data (public and `hiervla-demos`) is 256.
    The config also runs through `lerobot-eval --config_path` in tests/test_cli.py."""
    import json

    import draccus
    from lerobot.envs.configs import EnvConfig

    from lerobot_hiervla import CONFIGS_DIR
    from lerobot_hiervla.libero.recorder import IMAGE_SIZE

    env = draccus.decode(EnvConfig, json.loads((CONFIGS_DIR / "hiervla_libero_eval.json").read_text())["env"])
    assert type(env).__name__ == "LiberoEnv"
    assert env.observation_height == env.observation_width == IMAGE_SIZE == 256


# ---------------------------------------------------------------------------- behaviour
def test_stage1_losses_fall_and_the_skill_space_orders_futures(tiny_vlm, tiny_dataset):
    """A few hundred steps of policy.forward: SNN and waypoint losses fall, and z of frames with alike
    futures ends closer than z of frames with different futures."""
    torch.manual_seed(0)
    cfg = tiny_config(tiny_vlm, stage="skill")
    policy = make_tiny_policy(cfg, tiny_dataset)
    frames = list(range(0, 120, 2))
    batch = train_batch(cfg, tiny_dataset, frames)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    history = []
    for step in range(200):
        pick = torch.randperm(len(frames))[:16]
        sub = {k: v[pick] if torch.is_tensor(v) and v.ndim else [v[i] for i in pick] if isinstance(v, list) else v
               for k, v in batch.items()}
        loss, logs = policy.forward(sub)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(logs)
    first, last = history[:20], history[-20:]
    for key in ("snn_loss", "waypoint_pose_loss"):
        before, after = np.mean([h[key] for h in first]), np.mean([h[key] for h in last])
        assert after < 0.7 * before, (key, before, after)
    alike, unlike = _pair_distances(policy, batch)
    assert unlike > 0.5, unlike  # spread over the unit sphere (||z_i - z_j||² in [0, 4]), not collapsed ...
    assert alike < 0.7 * unlike, (alike, unlike)  # ... and ordered by future similarity


def _pair_distances(policy, batch) -> tuple[float, float]:
    """Mean ||z_i - z_j||² of pairs with alike futures (w > 0.8) and of unlike ones (w < 0.2)."""
    was_training = policy.training
    policy.eval()
    with torch.no_grad():
        z = policy._skill(batch)
        w = policy.future_similarity(batch["index"])
    policy.train(was_training)
    dist = torch.cdist(z, z).pow(2)
    off = ~torch.eye(len(z), dtype=torch.bool)
    alike, unlike = (w > 0.8) & off, (w < 0.2) & off
    assert alike.sum() > 20 and unlike.sum() > 20
    return float(dist[alike].mean()), float(dist[unlike].mean())


def test_training_builds_the_decoder_inputs_select_action_builds(tiny_vlm, tiny_dataset, stage1_checkpoint):
    """Replay episode 1 through select_action; for each frame t the stage-2 training inputs of the decoder
    (z source, EEF history, k, query times) at k = t mod H are the ones the policy used at step t."""
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint))
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    seen = []
    acting_decoder, _ = policy.acting_modules()  # stage 2's weight average, by default
    acting_decoder.register_forward_hook(
        lambda mod, args, out: seen.append([a.clone() if torch.is_tensor(a) else a for a in args]))
    policy.reset()
    frames = list(range(30, 60))
    for i in frames:
        raw = torch.utils.data.default_collate([tiny_dataset[i]])
        obs = {k: v for k, v in preprocess(cfg, tiny_dataset, raw).items() if k.startswith("observation")}
        policy.select_action(obs)
    assert len(seen) == len(frames)
    batch = train_batch(cfg, tiny_dataset, frames)
    policy.train()
    policy._control_skill(batch)  # builds the skill cache
    h = cfg.skill_horizon
    k = torch.tensor([t % h for t in range(len(frames))])
    z0 = policy._skill_cache.lookup(batch["index"] - k, policy.state_table())
    inputs = policy.control_decoder_inputs(batch, z0, k)
    for t, (z, history, k_inf, queries) in enumerate(seen):
        torch.testing.assert_close(inputs["z"][t], z[0], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(inputs["history"][t], history[0], atol=1e-6, rtol=0)
        assert int(inputs["k"][t]) == int(k_inf[0]) == t % h
        assert inputs["query_times"] == queries


def test_changing_the_waypoints_changes_the_actions(tiny_vlm, tiny_dataset, stage1_checkpoint):
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint))
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    batch = train_batch(cfg, tiny_dataset, [5, 50])
    state = policy.state_features(batch["observation.state"])
    k = torch.tensor([0, 0])
    waypoints = state[:, None].repeat(1, len(cfg.waypoint_query_times), 1)
    noise = torch.randn(2, cfg.chunk_size, cfg.action_dim)
    with torch.no_grad():
        here = policy.low_level.sample(policy.low_level.condition(batch[cfg.wrist_camera_key], state, k, waypoints),
                                       noise=noise)
        moved = waypoints.clone()
        moved[..., :3] += 2.0  # the subgoals two position units away
        there = policy.low_level.sample(policy.low_level.condition(batch[cfg.wrist_camera_key], state, k, moved),
                                        noise=noise)
        again = policy.low_level.sample(policy.low_level.condition(batch[cfg.wrist_camera_key], state, k, waypoints),
                                        noise=noise)
    torch.testing.assert_close(here, again)  # deterministic given the noise ...
    # ... and steered by the waypoints (at random weights the two subgoal tokens move every action; a
    # low level that dropped them would give exactly `here`)
    assert (here - there).abs().mean() > 1e-2, (here - there).abs().mean()


def test_the_skill_conditioned_ablation_reads_z_and_ignores_the_waypoints(tiny_vlm, tiny_dataset, stage1_checkpoint):
    """low_level_conditioning='skill' (the waypoint-interface ablation): the low level sees z, not the
    waypoints, trains its z input in stage 2, and a whole select_action runs."""
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                      low_level_conditioning="skill")
    policy = make_tiny_policy(cfg, tiny_dataset)
    low = policy.low_level
    assert not hasattr(low, "waypoint_in") and not hasattr(low, "query_id")  # nothing unused (DDP)
    batch = train_batch(cfg, tiny_dataset, [5, 50])
    loss, _ = policy.forward(batch)
    loss.backward()
    assert low.skill_in.weight.grad is not None and low.skill_in.weight.grad.abs().sum() > 0
    assert low.skill_in.weight in set(policy.get_optim_params())
    policy.eval()
    state = policy.state_features(batch["observation.state"])
    k = torch.tensor([0, 0])
    waypoints = state[:, None].repeat(1, len(cfg.waypoint_query_times), 1)
    z = torch.nn.functional.normalize(torch.randn(2, cfg.skill_dim), dim=-1)
    noise = torch.randn(2, cfg.chunk_size, cfg.action_dim)
    wrist = batch[cfg.wrist_camera_key]
    with torch.no_grad():
        here = low.sample(low.condition(wrist, state, k, waypoints, z=z), noise=noise)
        moved_waypoints = low.sample(low.condition(wrist, state, k, waypoints + 2.0, z=z), noise=noise)
        other_skill = low.sample(low.condition(wrist, state, k, waypoints, z=z.flip(0)), noise=noise)
    torch.testing.assert_close(here, moved_waypoints)  # the waypoints do not reach it ...
    assert (here - other_skill).abs().mean() > 1e-2  # ... and z does
    with pytest.raises(ValueError, match="z=z"):
        low.condition(wrist, state, k, waypoints)
    policy.reset()
    raw = torch.utils.data.default_collate([tiny_dataset[5]])
    obs = {key: v for key, v in preprocess(cfg, tiny_dataset, raw).items() if key.startswith("observation")}
    with torch.no_grad():
        action = policy.select_action(obs)
    assert action.shape == (1, cfg.action_dim) and torch.isfinite(action).all()


def test_an_unknown_low_level_conditioning_is_refused():
    with pytest.raises(ValueError, match="low_level_conditioning='wp'.*'waypoints'"):
        HierVLAConfig(low_level_conditioning="wp")
