"""The teacher-forced replay (`lerobot_hiervla.study.replay`) through a real, tiny LeRobot ACT policy saved the
way lerobot-train saves it (weights and processors), on the synthetic LIBERO-schema dataset."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from lerobot_hiervla.study.replay import apply_overrides, replay_actions


@pytest.fixture(scope="module")
def tiny_act(tiny_dataset, tmp_path_factory):
    import torch
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(0)
    features = dataset_to_policy_features(tiny_dataset.meta.features)
    cfg = ACTConfig(input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
                    output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
                    device="cpu", pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64,
                    n_encoder_layers=1, n_decoder_layers=1, chunk_size=4, n_action_steps=4, use_vae=False)
    out = tmp_path_factory.mktemp("act") / "pretrained_model"
    ACTPolicy(cfg).save_pretrained(out)
    pre, post = make_pre_post_processors(cfg, dataset_stats=tiny_dataset.meta.stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def recorded(ds) -> dict[int, list[np.ndarray]]:
    """{episode: its recorded actions, (A,) each}, read straight from the dataset's table."""
    out = defaultdict(list)
    for row in ds.hf_dataset:
        out[int(row["episode_index"])].append(np.asarray(row["action"]))
    return out


def test_the_replay_compares_the_policy_with_the_recorded_actions_and_with_zero_motion(tiny_act, tiny_dataset):
    actions = recorded(tiny_dataset)
    out = replay_actions(tiny_act, tiny_dataset.repo_id, tiny_dataset.root, episodes_per_task=1, frames=6,
                         allowed_episodes={2, 3})
    tasks = sorted(out["per_task"])
    assert out["frames"] == 6 * len(tasks) and all(t["frames"] == 6 for t in out["per_task"].values())
    first_frames = [a for ep in (2, 3) for a in actions[ep][:6]][: out["frames"]]
    zero = np.mean([np.abs(a[:6]).mean() for a in first_frames])  # always-zero motion, computed independently
    assert out["zero_motion_err"] == pytest.approx(zero, abs=1e-4)
    assert np.isfinite(out["arm_err"]) and out["arm_err"] > 0 and 0.0 <= out["gripper_sign_agree"] <= 1.0
    assert out["beats_zero_motion"] == (out["arm_err"] < out["zero_motion_err"])
    assert out["episodes_per_task"] == 1

    whole = replay_actions(tiny_act, tiny_dataset.repo_id, tiny_dataset.root, episodes_per_task=2, frames=100)
    assert whole["frames"] == sum(len(a) for a in actions.values())  # frames cap at each episode's length

    with pytest.raises(ValueError, match=r"no episode of .* is among the allowed ones \[99\]"):
        replay_actions(tiny_act, tiny_dataset.repo_id, tiny_dataset.root, allowed_episodes={99})
    with pytest.raises(ValueError, match="frames=0 must be >= 1"):
        replay_actions(tiny_act, tiny_dataset.repo_id, tiny_dataset.root, frames=0)


def test_overrides_change_the_policy_as_it_is_replayed_and_bad_ones_are_named(tiny_act, tiny_dataset):
    args = (tiny_act, tiny_dataset.repo_id, tiny_dataset.root)
    chunked = replay_actions(*args, episodes_per_task=1, frames=8)
    every_frame = replay_actions(*args, episodes_per_task=1, frames=8, overrides=["--policy.n_action_steps=1"])
    assert chunked["overrides"] == {} and every_frame["overrides"] == {"n_action_steps": 1}
    assert every_frame["arm_err"] != pytest.approx(chunked["arm_err"], abs=1e-7)  # a new chunk at every frame
    assert every_frame["zero_motion_err"] == chunked["zero_motion_err"]

    from lerobot.policies.act.configuration_act import ACTConfig

    cfg = ACTConfig()
    assert apply_overrides(cfg, ["--policy.temporal_ensemble_coeff=0.01", "--policy.use_vae=false"]) == \
        {"temporal_ensemble_coeff": 0.01, "use_vae": False}  # a field that defaults to None: read as JSON
    with pytest.raises(ValueError, match="ACTConfig has no field 'no_such_field'"):
        apply_overrides(cfg, ["--policy.no_such_field=1"])
    with pytest.raises(ValueError, match="expected --policy.KEY=VALUE"):
        apply_overrides(cfg, ["n_action_steps=1"])
    with pytest.raises(ValueError, match="use_vae is a bool"):
        apply_overrides(cfg, ["--policy.use_vae=maybe"])
