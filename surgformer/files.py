"""Where the project's files are (CONF, the config groups) and writes that never leave half a file: the new
content goes to a temporary file beside the target, renamed over it only once complete (a full disk or a kill
mid-write leaves the previous file as it was)."""

from __future__ import annotations

import os
from pathlib import Path


def atomic_write(path: str | os.PathLike, write) -> None:
    """`write(tmp_path)` writes the content; then it replaces `path` in one rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


CONF = Path(__file__).resolve().parents[1] / "conf"  # the config groups (a checkout's conf/)
