"""Atomic file writes: a reader, or a crash mid-write, sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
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
