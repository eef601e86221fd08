"""Config validation: each bad value fails at construction with a message naming the field and the fix."""

import pytest

from lerobot.configs import FeatureType, PolicyFeature
from lerobot_hiervla.configuration_hiervla import HierVLAConfig


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"stage": "pretrain"}, "stage='pretrain'"),
        ({"stage": "control"}, "--policy.skill_checkpoint"),
        ({"n_action_steps": 0}, "n_action_steps=0"),
        ({"n_action_steps": 11, "chunk_size": 10}, "n_action_steps=11"),
        ({"skill_horizon": 0}, "skill_horizon=0"),
        ({"waypoint_query_times": [5, 12], "skill_horizon": 10}, "waypoint_query_times"),
        ({"snn_temperature": 0.0}, "snn_temperature"),
        ({"traj_similarity_bandwidth": -1.0}, "traj_similarity_bandwidth"),
        ({"inference_dtype": "float16"}, "inference_dtype"),
        ({"low_level_dim": 30, "low_level_heads": 4}, "low_level_dim=30"),
        ({"skill_encoder_dim": 100, "skill_encoder_heads": 8}, "skill_encoder_dim=100"),
        ({"side_camera_key": "observation.images.image2"}, "must differ"),
        ({"flow_loss_weight": -1}, "flow_loss_weight"),
    ],
)
def test_invalid_values_raise_with_the_field_name(kwargs, fragment):
    with pytest.raises(ValueError, match="HierVLAConfig") as err:
        HierVLAConfig(**kwargs)
    assert fragment in str(err.value)


def test_defaults_follow_the_paper():
    cfg = HierVLAConfig()
    assert cfg.type == "hiervla"
    assert cfg.chunk_size == 10 and cfg.num_denoise_steps == 10 and cfg.n_action_steps == 1
    assert cfg.waypoint_query_times == [5, 10]  # midpoint and endpoint of the 10-step horizon
    assert cfg.push_to_hub is False
    assert cfg.side_camera_key == "observation.images.image"
    assert cfg.wrist_camera_key == "observation.images.image2"
    assert cfg.observation_delta_indices is None  # future states come from the index lookup
    assert cfg.action_delta_indices == list(range(10))


def test_stage_presets():
    assert HierVLAConfig(stage="skill").get_optimizer_preset().lr == HierVLAConfig().skill_stage_lr
    joint = HierVLAConfig(stage="joint", skill_horizon=1)
    assert joint.get_optimizer_preset().lr == joint.joint_stage_lr
    assert HierVLAConfig(optimizer_lr=3e-4).get_scheduler_preset().peak_lr == 3e-4


def _features(cams=("observation.images.image", "observation.images.image2"), state_dim=8):
    feats = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64)) for k in cams}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    return feats


def test_validate_features_names_missing_camera():
    cfg = HierVLAConfig(input_features=_features(cams=("observation.images.front", "observation.images.image2")),
                        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    with pytest.raises(ValueError, match=r"observation\.images\.image'.*side_camera_key"):
        cfg.validate_features()


def test_validate_features_names_state_dim():
    cfg = HierVLAConfig(input_features=_features(state_dim=6),
                        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    with pytest.raises(ValueError, match="eef_pose_dims"):
        cfg.validate_features()


def test_validate_features_requires_action():
    cfg = HierVLAConfig(input_features=_features(), output_features={})
    with pytest.raises(ValueError, match="action"):
        cfg.validate_features()
