import os
import sys
from pathlib import Path

import pytest

# Offline by construction: nothing in the suite may reach a hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def tiny_vlm(tmp_path_factory) -> Path:
    from lerobot_hiervla.vlm_factory import build_tiny_vlm

    return build_tiny_vlm(tmp_path_factory.mktemp("vlm") / "tiny_smolvlm")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """4 synthetic episodes x 30 frames, LIBERO schema, 64 px images (fast to read)."""
    from lerobot_hiervla.synthetic import make_synthetic_libero_dataset

    return make_synthetic_libero_dataset(tmp_path_factory.mktemp("data") / "synthetic")


@pytest.fixture(scope="session", autouse=True)
def isolated_caches(tmp_path_factory):
    os.environ["HIERVLA_CACHE"] = str(tmp_path_factory.mktemp("hiervla_cache"))


@pytest.fixture(scope="session")
def stage1_checkpoint(tiny_vlm, tiny_dataset, tmp_path_factory) -> Path:
    """A (briefly trained) stage-1 checkpoint folder, saved the way lerobot-train saves it."""
    import torch
    from helpers import make_tiny_policy, tiny_config, train_batch

    torch.manual_seed(0)
    cfg = tiny_config(tiny_vlm, stage="skill")
    policy = make_tiny_policy(cfg, tiny_dataset)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    batch = train_batch(cfg, tiny_dataset, list(range(0, 120, 10)))
    for _ in range(3):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = tmp_path_factory.mktemp("stage1") / "pretrained_model"
    policy.save_pretrained(out)
    return out

