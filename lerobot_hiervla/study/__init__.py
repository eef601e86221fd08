"""`hiervla-study`: HierVLA and LeRobot's own policies trained on the same LIBERO demonstrations for the
same wall-clock budget, evaluated with `lerobot-eval`, reported with tables and plots (see `cli`)."""

from lerobot_hiervla.study.protocol import Settings

__all__ = ["Settings", "run_study"]


def run_study(*args, **kwargs):
    from lerobot_hiervla.study.cli import run_study as _run

    return _run(*args, **kwargs)
