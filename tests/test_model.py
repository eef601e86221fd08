"""Policy behaviour: targets, losses, stages, caching, inference counters, save/load, bad input."""

import math
import threading
import time

import pytest
import torch
from helpers import make_tiny_policy, preprocess, tiny_config, train_batch

from lerobot_hiervla.future_states import StateTable

FRAMES = [0, 3, 17, 29, 30, 44, 61, 77, 90, 95, 110, 119]


def test_future_state_lookup_equals_dataset_rows(tiny_dataset):
    table = StateTable.from_metadata(tiny_dataset.meta)
    assert len(table) == tiny_dataset.num_frames
    index = torch.tensor(FRAMES)
    offsets = torch.tensor([-4, -1, 0, 1, 5, 10, 40])
    states, valid = table.gather(index, offsets)
    for b, i in enumerate(FRAMES):
        ep = int(tiny_dataset[i]["episode_index"])
        ep_from = int(tiny_dataset.meta.episodes["dataset_from_index"][ep])
        ep_to = int(tiny_dataset.meta.episodes["dataset_to_index"][ep]) - 1
        for o_idx, o in enumerate(offsets.tolist()):
            j = min(max(i + o, ep_from), ep_to)  # clamped to the episode, as LeRobot clamps deltas
            torch.testing.assert_close(states[b, o_idx], tiny_dataset[j]["observation.state"], rtol=0, atol=0)
            assert bool(valid[b, o_idx]) == (ep_from <= i + o <= ep_to)


def test_waypoint_targets_and_shapes(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    policy = make_tiny_policy(cfg, tiny_dataset)
    batch = train_batch(cfg, tiny_dataset, FRAMES[:4])
    targets, _ = policy._lookup(batch["index"], torch.tensor(cfg.waypoint_query_times))
    assert targets.shape == (4, len(cfg.waypoint_query_times), 11)  # xyz + rot6d + 2 gripper
    # Target = the state features of the dataset's own state at t + q (as select_action computes them
    # from the preprocessed batch, which leaves the state raw).
    q = cfg.waypoint_query_times[-1]
    for b, i in enumerate(FRAMES[:4]):
        raw = torch.utils.data.default_collate([tiny_dataset[min(i + q, 29)]])
        torch.testing.assert_close(raw["observation.state"], preprocess(cfg, tiny_dataset, raw)["observation.state"])
        expected = policy.state_features(raw["observation.state"])[0]
        torch.testing.assert_close(targets[b, -1], expected, rtol=1e-5, atol=1e-5)
    z = torch.nn.functional.normalize(torch.randn(4, cfg.skill_dim), dim=-1)
    history = torch.randn(4, cfg.eef_history_length, 11)
    out = policy.waypoint_decoder(z, history, torch.tensor([0, 1, 2, 3]), cfg.waypoint_query_times)
    assert out.shape == (4, len(cfg.waypoint_query_times), 11)


def test_different_instruction_changes_z(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    raw = torch.utils.data.default_collate([tiny_dataset[0], tiny_dataset[0]])
    raw["task"] = ["put the black bowl on the plate", "open the top drawer of the cabinet"]
    batch = preprocess(cfg, tiny_dataset, raw)
    with torch.no_grad():
        z = policy._skill(batch)
    assert z.shape == (2, cfg.skill_dim)
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(2))
    assert (z[0] - z[1]).abs().max() > 1e-4


def test_flow_loss_falls_on_a_fixed_batch(tiny_vlm, tiny_dataset, stage1_checkpoint):
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint))
    policy = make_tiny_policy(cfg, tiny_dataset)
    batch = train_batch(cfg, tiny_dataset, FRAMES)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    losses = []
    for _ in range(40):
        torch.manual_seed(0)  # same noise, flow times and k: a fixed objective
        loss, logs = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(logs["flow_loss"])
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize("attention", ["full", "prefix"])
def test_padded_actions_do_not_move_the_policy_loss(tiny_vlm, tiny_dataset, stage1_checkpoint, attention):
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                      low_level_attention=attention)
    policy = make_tiny_policy(cfg, tiny_dataset)
    batch = train_batch(cfg, tiny_dataset, [27, 28, 29])  # chunks run past the episode end
    assert batch["action_is_pad"].any()
    garbage = dict(batch)
    garbage["action"] = batch["action"].masked_fill(batch["action_is_pad"][..., None], 1e4)
    policy.forward(batch)  # builds the skill cache first (its DataLoader draws from the global RNG)
    torch.manual_seed(1)
    a, _ = policy.forward(batch)
    torch.manual_seed(1)
    b, _ = policy.forward(garbage)
    torch.testing.assert_close(a, b)


def test_skill_stage_logs_every_component_as_float(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm, stage="skill")
    policy = make_tiny_policy(cfg, tiny_dataset)
    loss, logs = policy.forward(train_batch(cfg, tiny_dataset, FRAMES))
    for key in ("snn_loss", "waypoint_pose_loss", "waypoint_gripper_loss", "loss"):
        assert isinstance(logs[key], float)
    loss.backward()
    assert policy.high_level.skill_encoder.head[-1].weight.grad is not None
    assert policy.high_level.vlm.vision_model.embeddings.patch_embedding.weight.grad is None  # frozen
    trainable = {id(p) for p in policy.get_optim_params()}
    assert all(id(p) not in trainable for p in policy.high_level.vlm.vision_model.parameters())


def test_joint_stage_trains_high_and_low_level(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm, stage="joint", skill_horizon=1)
    policy = make_tiny_policy(cfg, tiny_dataset)
    loss, logs = policy.forward(train_batch(cfg, tiny_dataset, FRAMES))
    assert {"snn_loss", "flow_loss", "waypoint_pose_loss"} <= set(logs)
    loss.backward()
    assert policy.high_level.skill_encoder.head[-1].weight.grad.abs().sum() > 0
    assert policy.low_level.denoiser.action_out.weight.grad.abs().sum() > 0


def test_stage2_leaves_every_high_level_weight_unchanged(tiny_vlm, tiny_dataset, stage1_checkpoint):
    from safetensors.torch import load_file

    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint))
    policy = make_tiny_policy(cfg, tiny_dataset)
    stage1 = load_file(str(stage1_checkpoint / "model.safetensors"))
    for k, v in policy.high_level.state_dict().items():  # loaded from stage 1 ...
        torch.testing.assert_close(v, stage1[f"high_level.{k}"], rtol=0, atol=0)
    before = {k: v.clone() for k, v in policy.high_level.state_dict().items()}
    trainable = {id(p) for p in policy.get_optim_params()}
    assert all(id(p) not in trainable for p in policy.high_level.parameters())
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    policy.train()
    assert not policy.high_level.training  # frozen parts stay in eval mode
    for _ in range(3):
        loss, _ = policy.forward(train_batch(cfg, tiny_dataset, FRAMES))
        opt.zero_grad()
        loss.backward()
        opt.step()
    for k, v in policy.high_level.state_dict().items():  # ... and never moved
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)


def test_stage2_training_batches_do_not_decode_the_side_camera(tiny_vlm, stage1_checkpoint, tmp_path):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy

    from lerobot_hiervla.processor_hiervla import make_hiervla_pre_post_processors
    from lerobot_hiervla.synthetic import make_synthetic_libero_dataset

    videos = make_synthetic_libero_dataset(tmp_path / "videos", episodes=2, frames=12, use_videos=True)
    side, wrist = "observation.images.image", "observation.images.image2"
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                      skill_cache_dir=str(tmp_path / "cache"))
    # As lerobot-train does: the training dataset first, then the policy from that dataset's metadata.
    train_set = LeRobotDataset(videos.repo_id, root=videos.root,
                               delta_timestamps=resolve_delta_timestamps(cfg, videos.meta))
    assert side in train_set[0]
    policy = make_policy(cfg, ds_meta=train_set.meta)
    item = train_set[3]
    assert side not in item and wrist in item  # the side camera's video is no longer decoded
    assert side in policy.config.input_features  # ... but inference still reads it
    pre, _ = make_hiervla_pre_post_processors(policy.config, train_set.meta.stats)
    loss, logs = policy.forward(pre(torch.utils.data.default_collate([train_set[i] for i in (3, 7, 15)])))
    assert torch.isfinite(loss) and logs["flow_loss"] > 0  # the cache read the side camera on its own
    # Inference with the same preprocessor still requires the side camera.
    obs = {k: v for k, v in torch.utils.data.default_collate([train_set[3]]).items()
           if k.startswith("observation.") or k == "task"}
    with pytest.raises(KeyError, match="observation.images.image"):
        pre(obs)
    # Stage 1 keeps every camera.
    stage1_set = LeRobotDataset(videos.repo_id, root=videos.root)
    make_policy(tiny_config(tiny_vlm, stage="skill"), ds_meta=stage1_set.meta)
    assert side in stage1_set[0]


def test_skill_cache_equals_direct_high_level_and_is_reused(tiny_vlm, tiny_dataset, stage1_checkpoint, tmp_path):
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                      skill_cache_dir=str(tmp_path))
    policy = make_tiny_policy(cfg, tiny_dataset)
    policy.forward(train_batch(cfg, tiny_dataset, FRAMES[:2]))
    cache = policy._skill_cache
    assert cache.z.shape == (tiny_dataset.num_frames, cfg.skill_dim)
    batch = preprocess(cfg, tiny_dataset, torch.utils.data.default_collate([tiny_dataset[i] for i in FRAMES]))
    with torch.no_grad():
        direct = policy._skill(batch)
    torch.testing.assert_close(cache.lookup(torch.tensor(FRAMES), policy.state_table()), direct, rtol=1e-4, atol=1e-5)
    files = list(tmp_path.glob("*.safetensors"))
    assert len(files) == 1
    # A second run with the same checkpoint + dataset + settings hits the cache ...
    again = make_tiny_policy(tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                                         skill_cache_dir=str(tmp_path)), tiny_dataset)
    again.forward(train_batch(cfg, tiny_dataset, FRAMES[:2]))
    assert again._skill_cache.path == files[0]
    # ... a changed stage-1 checkpoint gives another key: the cache is invalidated, not reused.
    import shutil

    from safetensors.torch import load_file, save_file

    from lerobot_hiervla.skill_cache import cache_key

    changed = tmp_path / "changed_stage1"
    shutil.copytree(stage1_checkpoint, changed)
    state = load_file(str(changed / "model.safetensors"))
    state["high_level.skill_encoder.query"] += 0.1
    save_file(state, str(changed / "model.safetensors"))
    other = make_tiny_policy(tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(changed),
                                         skill_cache_dir=str(tmp_path)), tiny_dataset)
    assert cache_key(other, tiny_dataset.root) != files[0].stem
    assert cache_key(again, tiny_dataset.root) == files[0].stem
    again.config.inference_dtype = "bfloat16"  # z computed in bf16 is another table
    assert cache_key(again, tiny_dataset.root) != files[0].stem


def test_skill_cache_of_a_video_dataset_equals_frame_by_frame_z(tiny_vlm, stage1_checkpoint, tmp_path, caplog):
    """The cache reads runs of consecutive frames; every frame's z must equal z of that frame read alone,
    across run boundaries (21 frames = a run of 16 + a run of 5) and episode boundaries. Its build record is
    what hiervla-study reads to plan a stage-2 budget."""
    import json
    import logging
    import time

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_hiervla.skill_cache import FRAMES_PER_READ, build_record_path
    from lerobot_hiervla.study.train import skill_cache_build_s
    from lerobot_hiervla.synthetic import make_synthetic_libero_dataset

    caplog.set_level(logging.INFO)

    frames = FRAMES_PER_READ + 5
    videos = make_synthetic_libero_dataset(tmp_path / "videos", episodes=2, frames=frames, use_videos=True)
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                      skill_cache_dir=str(tmp_path / "cache"))
    policy = make_tiny_policy(cfg, videos)
    before = time.time()
    policy.forward(train_batch(cfg, videos, [0, frames + 3]))
    cache = policy._skill_cache
    plain = LeRobotDataset(videos.repo_id, root=videos.root)  # frame by frame, no runs
    every = list(range(2 * frames))
    batch = preprocess(cfg, plain, torch.utils.data.default_collate([plain[i] for i in every]))
    with torch.no_grad():
        direct = policy._skill(batch)
    torch.testing.assert_close(cache.lookup(torch.tensor(every), policy.state_table()), direct,
                               rtol=1e-4, atol=1e-5)
    assert f"{2 * frames}/{2 * frames} frames" in caplog.text
    record = json.loads(build_record_path(cache.path).read_text())
    assert record["frames"] == 2 * frames and record["processes"] == 1 and record["build_s"] > 0
    # The study charges the build to the segment that made it, and not to a segment that starts later.
    assert skill_cache_build_s(tmp_path / "cache", before) == record["build_s"]
    assert skill_cache_build_s(tmp_path / "cache", time.time() + 1) == 0.0


def _obs(cfg, tiny_dataset, frames):
    batch = preprocess(cfg, tiny_dataset, torch.utils.data.default_collate([tiny_dataset[i] for i in frames]))
    return {k: v for k, v in batch.items() if k.startswith("observation")}


@pytest.mark.parametrize("n_action_steps", [1, 2, 3, 5, 10])
def test_vlm_runs_once_per_skill_horizon(tiny_vlm, tiny_dataset, n_action_steps):
    cfg = tiny_config(tiny_vlm, n_action_steps=n_action_steps, chunk_size=10, skill_horizon=4)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    vlm_forward = []
    policy.high_level.vlm.text_model.register_forward_hook(lambda *a: vlm_forward.append(1))
    obs = _obs(cfg, tiny_dataset, [0, 40])  # batch of 2 envs
    for episode_len in (13, 8):
        policy.reset()
        policy.reset_counters()
        vlm_forward.clear()
        for _ in range(episode_len):
            action = policy.select_action(obs)
            assert action.shape == (2, 7)
        horizons = [min(4, episode_len - s) for s in range(0, episode_len, 4)]
        assert len(vlm_forward) == policy.vlm_calls == math.ceil(episode_len / 4)
        assert policy.low_level_calls == sum(math.ceil(h / n_action_steps) for h in horizons)


def test_select_action_handles_eval_sized_images(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    obs = _obs(cfg, tiny_dataset, [0])
    for key in (cfg.side_camera_key, cfg.wrist_camera_key):  # lerobot-eval's LIBERO images: 360 x 360
        obs[key] = torch.nn.functional.interpolate(obs[key], size=(360, 360))
    assert torch.isfinite(policy.select_action(obs)).all()


def test_save_load_is_bit_exact_and_strict(tiny_vlm, tiny_dataset, tmp_path):
    from lerobot_hiervla.modeling_hiervla import HierVLAPolicy

    cfg = tiny_config(tiny_vlm)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = HierVLAPolicy.from_pretrained(tmp_path / "ckpt")
    a, b = policy.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    obs = _obs(cfg, tiny_dataset, [5])
    torch.manual_seed(3)
    x = policy.select_action(obs)
    torch.manual_seed(3)
    y = loaded.select_action(obs)
    assert torch.equal(x, y)
    # Strict: a checkpoint missing a tensor is an error, never a silently random part.
    from safetensors.torch import load_file, save_file

    state = load_file(str(tmp_path / "ckpt" / "model.safetensors"))
    state.pop("low_level.denoiser.action_out.weight")
    save_file(state, str(tmp_path / "ckpt" / "model.safetensors"))
    with pytest.raises(RuntimeError, match="action_out"):
        HierVLAPolicy.from_pretrained(tmp_path / "ckpt")


def test_a_save_cut_short_never_loads_as_a_valid_checkpoint(tiny_vlm, tiny_dataset, tmp_path, monkeypatch):
    from lerobot.policies import pretrained

    from lerobot_hiervla.modeling_hiervla import HierVLAPolicy

    policy = make_tiny_policy(tiny_config(tiny_vlm), tiny_dataset)

    def killed_mid_write(model, filename):
        with open(filename, "wb") as f:
            f.write(b"\x00" * 100)  # the first bytes of the weights, then the process dies
        raise KeyboardInterrupt

    monkeypatch.setattr(pretrained, "save_model_as_safetensor", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        policy.save_pretrained(tmp_path / "ckpt")
    assert not (tmp_path / "ckpt" / "model.safetensors").exists()  # the truncated file never got there
    with pytest.raises(Exception):
        HierVLAPolicy.from_pretrained(tmp_path / "ckpt")
    (tmp_path / "torn").mkdir()
    monkeypatch.undo()
    policy.save_pretrained(tmp_path / "torn")
    data = (tmp_path / "torn" / "model.safetensors").read_bytes()
    (tmp_path / "torn" / "model.safetensors").write_bytes(data[: len(data) // 2])  # torn by something else
    with pytest.raises(Exception, match="(?i)safetensor|header|incomplete|deserializ"):
        HierVLAPolicy.from_pretrained(tmp_path / "torn")


def test_model_card_tells_how_to_use(tiny_vlm, tiny_dataset, monkeypatch):
    from huggingface_hub import ModelCard

    # LeRobot validates the card's YAML against the hub at push time; no hub here, so skip that call.
    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)
    cfg = tiny_config(tiny_vlm, repo_id="me/hiervla_libero")
    policy = make_tiny_policy(cfg, tiny_dataset)
    card = str(policy.generate_model_card("local/data", "hiervla", None, None))
    for needle in ("pip install '.[libero]'", "hiervla-libero-setup", "--policy.stage=skill", "--policy.stage=control",
                   "lerobot-eval --policy.path=me/hiervla_libero", "--env.type=libero"):
        assert needle in card, needle


# ---------------------------------------------------------------------------- bad input, early errors
def test_missing_camera_key_names_it(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    obs = _obs(cfg, tiny_dataset, [0])
    obs.pop("observation.images.image2")
    with pytest.raises(KeyError, match=r"observation\.images\.image2.*rename_map"):
        policy.select_action(obs)
    raw = torch.utils.data.default_collate([tiny_dataset[0]])
    raw.pop("observation.images.image2")
    with pytest.raises(KeyError, match=r"observation\.images\.image2"):
        preprocess(cfg, tiny_dataset, raw)


def test_wrong_state_and_action_dims_are_named(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    policy = make_tiny_policy(cfg, tiny_dataset)
    obs = _obs(cfg, tiny_dataset, [0])
    obs["observation.state"] = obs["observation.state"][:, :7]
    with pytest.raises(ValueError, match=r"observation\.state.*7.*8"):
        policy.select_action(obs)
    batch = train_batch(cfg, tiny_dataset, [0, 1])
    batch["action"] = batch["action"][..., :6]
    with pytest.raises(ValueError, match="'action' must be"):
        policy.forward(batch)
    raw = torch.utils.data.default_collate([tiny_dataset[0]])
    raw["observation.state"] = raw["observation.state"][:, :7]
    with pytest.raises(ValueError, match="observation.state"):
        preprocess(cfg, tiny_dataset, raw)


def test_missing_task_is_named(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    make_tiny_policy(cfg, tiny_dataset)
    raw = torch.utils.data.default_collate([tiny_dataset[0]])
    raw.pop("task")
    with pytest.raises(KeyError, match="'task'"):
        preprocess(cfg, tiny_dataset, raw)


def test_control_stage_requires_a_matching_checkpoint(tiny_vlm, tiny_dataset, stage1_checkpoint, tmp_path):
    with pytest.raises(ValueError, match="skill_checkpoint"):
        tiny_config(tiny_vlm, stage="control")
    with pytest.raises(FileNotFoundError, match="pretrained_model"):
        make_tiny_policy(tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(tmp_path)), tiny_dataset)
    with pytest.raises(ValueError, match=r"skill_dim: checkpoint 16 vs this run 24"):
        make_tiny_policy(tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                                     skill_dim=24), tiny_dataset)
    other_vlm = tmp_path / "other_vlm"
    import shutil

    shutil.copytree(tiny_vlm, other_vlm)
    with pytest.raises(ValueError, match="vlm_model_name"):
        make_tiny_policy(tiny_config(other_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint)),
                         tiny_dataset)


def test_unsupported_vlm_is_refused(tmp_path, tiny_dataset):
    from transformers import LlamaConfig

    LlamaConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, vocab_size=300).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="SmolVLM"):
        make_tiny_policy(tiny_config(tmp_path), tiny_dataset)


def test_parallel_episodes_in_threads_match_sequential_ones(tiny_vlm, tiny_dataset):
    """lerobot-eval --env.max_parallel_tasks runs tasks in threads sharing one policy: each thread's episode
    keeps its own step, skill, queue and history, and gives the actions and counters it gives alone."""
    import threading

    cfg = tiny_config(tiny_vlm, skill_horizon=4, n_action_steps=2)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    episodes = {"a": _obs(cfg, tiny_dataset, [0]), "b": _obs(cfg, tiny_dataset, [70])}

    def run(name, out, barrier=None):
        policy.reset()
        actions = []
        for _ in range(13):
            if barrier is not None:
                barrier.wait()  # lockstep: the two episodes interleave step by step
            actions.append(policy.select_action(episodes[name]))
        policy.reset()
        out[name] = torch.cat(actions)

    torch.manual_seed(0)
    policy.reset_counters()
    alone = {}
    for name in episodes:
        run(name, alone)
    sequential = list(policy.telemetry.episodes)
    torch.manual_seed(0)
    policy.telemetry.episodes.clear()
    together, barrier = {}, threading.Barrier(2)
    threads = [threading.Thread(target=run, args=(n, together, barrier)) for n in episodes]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for name in episodes:
        torch.testing.assert_close(together[name], alone[name], rtol=0, atol=0)
    assert len(policy.telemetry.episodes) == 2
    for ep in sequential + policy.telemetry.episodes:
        assert (ep["steps"], ep["vlm_calls"], ep["low_level_calls"]) == (13, 4, 7)  # ceil(13/4); 2+2+2+1 calls
    assert policy.vlm_calls == 16 and policy.low_level_calls == 28  # 4 episodes in all


def test_skill_prefetch_keeps_the_counters_uses_the_early_observation_and_is_discarded_on_reset(
        tiny_vlm, tiny_dataset):
    """skill_prefetch_steps=K: the next horizon's skill is computed in the background on the observation of
    step H - K; the episode still makes ceil(T / H) VLM calls; reset() drops a pending query; batch 2."""
    cfg = tiny_config(tiny_vlm, skill_horizon=4, skill_prefetch_steps=1)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    frames = [[i, 60 + i] for i in range(13)]  # a batch of 2 envs, a new observation every step
    seen = []
    original = policy._compute_skill
    policy._compute_skill = lambda batch: (seen.append(batch["observation.state"].clone()), original(batch))[1]
    policy.reset_counters()
    policy.reset()
    used = []
    for t, f in enumerate(frames):
        obs = _obs(cfg, tiny_dataset, f)
        policy.select_action(obs)
        if t % 4 == 0:
            used.append(policy.episode.z.clone())
    assert policy.vlm_calls == math.ceil(13 / 4)
    # step 12 took the last prefetched skill: no query thread outlives its query (an idle one slows the
    # control thread's calls on a CPU, see _prefetch_skill)
    deadline = time.monotonic() + 10
    while any(t.name.startswith("hiervla-skill") for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("hiervla-skill")]
    # queries: step 0 (synchronous), then steps 3, 7, 11 (= H - K of each horizon) for the next horizon
    expected_states = [_obs(cfg, tiny_dataset, frames[t])["observation.state"] for t in (0, 3, 7, 11)]
    assert len(seen) == 4
    for got, want in zip(seen, expected_states, strict=True):
        torch.testing.assert_close(got, want)
    with torch.no_grad():  # the skill used from step 4 on is the one of step 3's observation
        torch.testing.assert_close(used[1], policy._skill(_obs(cfg, tiny_dataset, frames[3])), atol=1e-5, rtol=1e-4)
    for _ in range(3):  # steps 13..15: step 15 = H - K starts a query for a horizon that never comes
        policy.select_action(_obs(cfg, tiny_dataset, frames[-1]))
    pending = policy.episode.pending
    assert pending is not None and policy.vlm_calls == 4
    policy.reset()
    if not pending.cancelled():
        pending.result()  # it finished in the background; its result is dropped
    policy.select_action(_obs(cfg, tiny_dataset, [100, 110]))
    fresh = _obs(cfg, tiny_dataset, [100, 110])["observation.state"]
    assert torch.equal(seen[-1], fresh)  # the new episode's first skill comes from its own observation
    assert policy.vlm_calls == 5  # the dropped query is not counted


def test_an_error_in_the_background_skill_query_surfaces_in_the_caller(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm, skill_horizon=4, skill_prefetch_steps=2)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    obs = _obs(cfg, tiny_dataset, [0])
    policy.reset()
    policy.select_action(obs)  # step 0: synchronous
    policy._skill = lambda batch: (_ for _ in ()).throw(RuntimeError("VLM exploded"))
    policy.select_action(obs)
    policy.select_action(obs)  # step 2 = H - K: the background query starts (and fails)
    policy.select_action(obs)
    with pytest.raises(RuntimeError, match="VLM exploded"):
        policy.select_action(obs)  # step 4: the boundary collects it
