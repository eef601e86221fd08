"""Local folder or hub id: a name that is not an existing path is looked up on the hub only when it has the
hub's `owner/name` form, so a mistyped local path fails as "not found" instead of a hub lookup."""

from __future__ import annotations

import re
from pathlib import Path

HUB_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")


def local_path_or_hub_id(name: str, field: str) -> Path | str:
    """An existing local path (as `Path`), or `name` itself when it is a hub id; else FileNotFoundError."""
    path = Path(name).expanduser()
    if path.exists():
        return path
    if HUB_ID.match(str(name)) and not str(name).startswith((".", "~")):
        return str(name)
    raise FileNotFoundError(
        f"{field}={name!r}: no such file or folder (absolute: {path.resolve()}), and it is not a hub id of the "
        "form 'owner/name'. Check the path, or pass a hub id."
    )
