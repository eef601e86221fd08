"""The report's figures (matplotlib, from the `bench` extra): success per policy and task, learning curve,
and a contact sheet of one successful and one failed HierVLA evaluation episode. Each returns the file
written, or None when the data it needs does not exist."""

from __future__ import annotations

from pathlib import Path

from lerobot_hiervla.study.evaluate import eval_info, sweep_variant
from lerobot_hiervla.study.protocol import NAS_SWEEP, Layout, Settings


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_plot(res: dict, path: Path) -> Path | None:
    pols = {p: r["eval"]["per_task"] for p, r in res["policies"].items() if r["eval"]["per_task"]}
    if not pols:
        return None
    plt = _plt()
    tasks = [str(t) for t in res["task_ids"]]
    width = 0.8 / len(pols)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.2 + 1.1 * len(tasks)), 3.4))
    for i, (p, per_task) in enumerate(pols.items()):
        xs = [j + i * width for j, t in enumerate(tasks) if t in per_task]
        ys = [100 * per_task[t]["success_rate"] for t in tasks if t in per_task]
        bars = ax.bar(xs, ys, width, label=p)
        ax.bar_label(bars, [f"{per_task[t]['successes']}/{per_task[t]['episodes']}" for t in tasks if t in per_task],
                     fontsize=6)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))], [f"task {t}" for t in tasks])
    ax.set_ylabel("success %")
    ax.set_ylim(0, 105)
    ax.set_title(f"{res['suite']}: success per policy and task")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def curve_plot(res: dict, path: Path) -> Path | None:
    curves = res.get("learning_curves", {})
    if not curves:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for p, pts in curves.items():
        ax.plot([q["train_wall_s"] / 60 for q in pts], [100 * q["success_rate"] for q in pts], "o-", label=p)
    ax.set_xlabel("training wall-clock (min)")
    ax.set_ylabel("success %")
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _frames(video: str, n: int):
    import av
    import numpy as np

    with av.open(video) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    return [frames[i] for i in idx]


def contact_sheet(layout: Layout, s: Settings, path: Path, n_frames: int = 6) -> Path | None:
    """One successful and one failed HierVLA episode of the final checkpoint, one row each: the first task of
    the plain evaluation with each outcome, else (a checkpoint that fails nothing at `n_action_steps` 1) from
    its `n_action_steps` sweep, in the sweep's order; each row's title names the task and the setting."""
    picked = {}
    for variant in [sweep_variant(k) for k in NAS_SWEEP]:
        for t in s.task_ids:
            info = eval_info(layout, variant, t)
            if not info or not info.get("per_task"):
                continue
            m = info["per_task"][0]["metrics"]
            for ok, video in zip(m.get("successes", []), m.get("video_paths", []), strict=False):
                if Path(video).is_file():
                    picked.setdefault(bool(ok), (variant, t, video))
        if len(picked) == 2:
            break
    if len(picked) < 2:
        return None
    plt = _plt()
    fig, axes = plt.subplots(2, n_frames, figsize=(1.6 * n_frames, 3.6))
    for row, ok in enumerate((True, False)):
        variant, t, video = picked[ok]
        for col, frame in enumerate(_frames(video, n_frames)):
            axes[row, col].imshow(frame)
            axes[row, col].axis("off")
        setting = variant.partition("@nas")[2] or "1"
        axes[row, 0].set_title(f"{'success' if ok else 'failure'}, task {t}, n_action_steps {setting}",
                               fontsize=8, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
