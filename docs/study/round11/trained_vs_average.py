"""Frames of one evaluation episode of a checkpoint with its trained weights (top row) and acting with its weight
average (bottom row): the same task, init state and seed, frames 0, 40, 80, 120, 160 and the last.

    python trained_vs_average.py <workdir>/eval 5562 0 0 trained_vs_average.png   # step, task, episode, output
"""

import sys
from pathlib import Path

import av
import numpy as np
from PIL import Image, ImageDraw


def frames(video: Path) -> list[np.ndarray]:
    with av.open(str(video)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]  # each (H, W, 3)


def main(evals: str, step: str, task: str, episode: str, out: str) -> None:
    rows, labels = [], []
    for variant, label in ((f"hiervla@step{step}", "trained weights"), (f"hiervla@ema@step{step}", "weight average")):
        videos = Path(evals) / variant / f"task{task}" / "videos" / f"libero_object_{task}"
        video = videos / f"eval_episode_{episode}.mp4"
        fr = frames(video)
        rows.append(np.concatenate([fr[min(i, len(fr) - 1)] for i in (0, 40, 80, 120, 160, len(fr) - 1)], axis=1))
        labels.append(f"{label}: {len(fr)} steps")  # 280 = the episode ran out its steps (no success)
    img = Image.fromarray(np.concatenate(rows, axis=0))  # (2 H, 6 W, 3)
    img = img.resize((img.width * 2, img.height * 2), Image.NEAREST)
    draw = ImageDraw.Draw(img)
    for k, label in enumerate(labels):
        draw.text((4, 4 + k * img.height // 2), label, fill=(255, 255, 0))
    img.save(out, optimize=True)


if __name__ == "__main__":
    main(*sys.argv[1:6])
