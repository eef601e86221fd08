"""The published SmolVLM2-500M architecture (random weights, offline) through one training step and one
select_action, with HierVLA's default sizes. Slow (~1 min on 2 cores) but part of `make test`."""

import pytest
import torch
from helpers import make_tiny_policy, preprocess, train_batch

from lerobot_hiervla.configuration_hiervla import HierVLAConfig
from lerobot_hiervla.vlm_factory import build_smolvlm2_500m_config_folder


@pytest.mark.slow
def test_smolvlm2_500m_architecture_trains_and_acts(tiny_dataset, tmp_path):
    folder = build_smolvlm2_500m_config_folder(tmp_path / "smolvlm2_500m")
    # joint needs skill_horizon=1 (one frame per sample); it trains every module at once at real size.
    cfg = HierVLAConfig(vlm_model_name=str(folder), load_vlm_weights=False, device="cpu", stage="joint",
                        skill_horizon=1, tokenizer_max_length=24)
    policy = make_tiny_policy(cfg, tiny_dataset)
    hl = policy.high_level
    assert hl.image_size == 512 and hl.tokens_per_image == 64  # 512 px / 16 patch / scale 4 -> 8 x 8
    assert len(hl.vlm.text_model.layers) == 16 and hl.vlm_dim == 960
    n_vlm = sum(p.numel() for p in hl.vlm.parameters())
    # 507.5 M in all = 460.2 M backbone + 47.3 M lm_head (dropped); 16 of 32 layers x 9.83 M dropped too.
    assert 302e6 < n_vlm < 304e6, n_vlm

    batch = train_batch(cfg, tiny_dataset, [3, 50])
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    loss, logs = policy.forward(batch)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert torch.isfinite(loss) and {"snn_loss", "flow_loss", "waypoint_pose_loss"} <= set(logs)

    policy.eval()
    raw = torch.utils.data.default_collate([tiny_dataset[3]])
    obs = {k: v for k, v in preprocess(cfg, tiny_dataset, raw).items() if k.startswith("observation")}
    for key in (cfg.side_camera_key, cfg.wrist_camera_key):  # 2 x 256^2 cameras, as in LIBERO data
        obs[key] = torch.nn.functional.interpolate(obs[key], size=(256, 256))
    action = policy.select_action(obs)
    assert action.shape == (1, 7) and torch.isfinite(action).all()
    assert policy.vlm_calls == 1 and policy.low_level_calls == 1
