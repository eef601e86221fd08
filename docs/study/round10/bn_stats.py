"""Per checkpoint: how far the wrist encoder's BatchNorm running statistics are from the statistics of its
inputs on training frames, in eval mode (what inference uses)."""
import sys, torch, numpy as np
from safetensors.torch import load_file
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_hiervla.low_level import WristEncoder

R = "/work/hiervla_study_r10"
ds = LeRobotDataset("local/hiervla_study", root=f"{R}/data")
rng = np.random.default_rng(0)
idx = sorted(rng.choice(len(ds), 384, replace=False).tolist())
imgs = torch.stack([ds[i]["observation.images.image2"] for i in idx])  # (N, 3, 128, 128) in [0, 1]
tasks = torch.tensor([int(ds[i]["task_index"]) for i in idx])
print("frames", imgs.shape, "per task", torch.bincount(tasks).tolist(), flush=True)
for ck in sys.argv[1:]:
    sd = load_file(f"{R}/runs/hiervla/stage2/train/checkpoints/{ck}/pretrained_model/model.safetensors")
    enc = WristEncoder(128, 96, None)
    enc.load_state_dict({k[len("low_level.wrist."):]: v for k, v in sd.items() if k.startswith("low_level.wrist.")})
    enc.eval()
    bns = [m for m in enc.backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    acc = {id(m): [] for m in bns}
    hooks = [m.register_forward_hook(lambda m, i, o: acc[id(m)].append(i[0].detach())) for m in bns]
    with torch.no_grad():
        for b in imgs.split(64):
            enc(b)
    for h in hooks:
        h.remove()
    z, r = [], []
    for m in bns:
        x = torch.cat(acc[id(m)])  # (N, C, h, w)
        mu, var = x.mean((0, 2, 3)), x.var((0, 2, 3))
        z.append(((m.running_mean - mu).abs() / (var + m.eps).sqrt()).mean().item())
        r.append((m.running_var / (var + m.eps)).log().abs().mean().exp().item())
    print(ck, "mean |running_mean - mean| / std per layer: max %.3f mean %.3f;" % (max(z), np.mean(z)),
          "running_var / var (geometric |log| mean): max %.3f mean %.3f" % (max(r), np.mean(r)), flush=True)
