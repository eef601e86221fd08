"""Generate a small multi-task LIBERO demo set with the scripted expert, and a contact sheet of it.

    python examples/generate_libero_demos.py --suite libero_object --task-ids 0 1 2 \
        --episodes-per-task 2 --out outputs/demos_libero_object [--sheet docs/demos_contact_sheet.png]

Init states 0..4 of every task are left for evaluation (`--init-state-offset 5`, as the demos are
meant for training). The contact sheet shows ~8 frames of one episode, agentview above, wrist below,
as stored (rotated 180 deg like HuggingFaceVLA/libero). Rerunning with the same --out resumes.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def contact_sheet(root: Path, repo_id: str, episode: int, out_png: Path, n_frames: int = 8) -> Path:
    """Tile n_frames evenly spaced frames of `episode`: row 1 agentview (image), row 2 wrist (image2)."""
    from PIL import Image, ImageDraw

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root, episodes=[episode])
    n = len(ds)
    idx = np.linspace(0, n - 1, n_frames).round().astype(int)
    rows = []
    for key in ("observation.images.image", "observation.images.image2"):
        tiles = [(ds[int(i)][key].permute(1, 2, 0).numpy() * 255).astype(np.uint8) for i in idx]
        rows.append(np.concatenate(tiles, axis=1))
    sheet = Image.fromarray(np.concatenate(rows, axis=0))
    draw = ImageDraw.Draw(sheet)
    for k, i in enumerate(idx):
        draw.text((k * 256 + 4, 4), f"t={i}", fill=(255, 255, 0))
    task = ds[0]["task"]
    canvas = Image.new("RGB", (sheet.width, sheet.height + 20), (0, 0, 0))
    canvas.paste(sheet, (0, 20))
    ImageDraw.Draw(canvas).text((4, 4), f"episode {episode}: {task}  (top: agentview, bottom: wrist)", fill=(255, 255, 255))
    out_png.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(out_png)
    return out_png


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task-ids", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes-per-task", type=int, default=2)
    p.add_argument("--init-state-offset", type=int, default=5)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("outputs/demos_libero_object"))
    p.add_argument("--sheet", type=Path, default=None, help="write a contact sheet PNG of episode 0")
    a = p.parse_args()

    from lerobot_hiervla.libero.demos_cli import generate_demos

    repo_id = f"local/{a.out.name}"
    summary = generate_demos(a.suite, a.task_ids, a.episodes_per_task, a.out, repo_id=repo_id,
                             init_state_offset=a.init_state_offset, workers=a.workers)
    print(json.dumps(summary, indent=1))
    if a.sheet is not None:
        print("contact sheet:", contact_sheet(a.out, repo_id, 0, a.sheet))


if __name__ == "__main__":
    main()
