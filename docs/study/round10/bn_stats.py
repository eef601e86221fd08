"""Per checkpoint: how far the wrist encoder's BatchNorm running statistics are from the statistics of its
inputs on training frames, in eval mode (what inference uses).

    python docs/study/round10/bn_stats.py DATASET_ROOT CKPT_DIR [CKPT_DIR ...]

DATASET_ROOT is the study's LeRobot dataset (<workdir>/data); each CKPT_DIR a HierVLA `pretrained_model` folder.
The wrist encoder's width, image size and camera come from each checkpoint's config.json.
"""
import json
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file

from lerobot_hiervla.low_level import WristEncoder

N_FRAMES, SEED = 384, 0
root, ckpts = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
ds = LeRobotDataset("local/hiervla_study", root=root)
idx = sorted(np.random.default_rng(SEED).choice(len(ds), N_FRAMES, replace=False).tolist())
frames = [ds[i] for i in idx]  # decoded once, shared by every checkpoint
print("frames", len(frames), "per task",
      torch.bincount(torch.tensor([int(f["task_index"]) for f in frames])).tolist(), flush=True)
for ck in ckpts:
    cfg = json.loads((ck / "config.json").read_text())
    imgs = torch.stack([f[cfg["wrist_camera_key"]] for f in frames])  # (N, 3, H, W) in [0, 1]
    enc = WristEncoder(cfg["low_level_dim"], cfg["wrist_image_size"], None)
    sd = load_file(str(ck / "model.safetensors"))
    enc.load_state_dict({k[len("low_level.wrist."):]: v for k, v in sd.items() if k.startswith("low_level.wrist.")})
    enc.eval()
    bns = [m for m in enc.backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    inputs = {id(m): [] for m in bns}
    hooks = [m.register_forward_hook(lambda m, i, o: inputs[id(m)].append(i[0].detach())) for m in bns]
    with torch.no_grad():
        for batch in imgs.split(64):
            enc(batch)
    for h in hooks:
        h.remove()
    mean_offset, var_ratio = [], []
    for m in bns:
        x = torch.cat(inputs[id(m)])  # (N, C, h, w)
        mu, var = x.mean((0, 2, 3)), x.var((0, 2, 3))
        mean_offset.append(((m.running_mean - mu).abs() / (var + m.eps).sqrt()).mean().item())
        var_ratio.append((m.running_var / (var + m.eps)).log().abs().mean().exp().item())
    print(ck, "mean |running_mean - mean| / std per layer: max %.3f mean %.3f;" % (max(mean_offset), np.mean(mean_offset)),
          "running_var / var (geometric |log| mean): max %.3f mean %.3f" % (max(var_ratio), np.mean(var_ratio)),
          flush=True)
