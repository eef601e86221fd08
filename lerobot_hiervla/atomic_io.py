"""Atomic file writes: a reader, or a crash mid-write, sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> None:
    """`write(tmp)` fills a temporary sibling of `path`, which then replaces `path` in one rename.

    The temporary name carries the process and thread id, so concurrent writers (DDP ranks, eval threads) never
    share one, and it ends in `.tmp`, so no reader that globs for the real suffix can pick it up. On an error
    the temporary file is removed and the error propagates; `path` is left as it was."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{threading.get_ident()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_save_folder(folder: str | Path, save: Callable[[Path], None]) -> None:
    """`save(scratch)` fills a scratch sibling of `folder`, whose files then move in one by one (each move atomic),
    weights first and JSON (configs) last: a save cut short leaves no truncated file, and a folder missing its
    config is never taken for a complete one."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scratch = folder.parent / f".{folder.name}.{os.getpid()}.partial"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    save(scratch)
    for f in sorted(scratch.iterdir(), key=lambda f: f.suffix == ".json"):
        os.replace(f, folder / f.name)
    scratch.rmdir()
