"""The parse cache: a parsed file's array, issues and info, keyed by the file's content hash, so an edited or
replaced file is never served stale. Entries live under data.cache_dir (default ~/.cache/surgformer)."""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

from surgformer.data.schema import Issue
from surgformer.files import atomic_write_text

CACHE_VERSION = "v3"  # bump when a parser's output changes: older entries are not read
def default_cache_dir() -> Path:
    env = os.environ.get("SURGFORMER_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "surgformer"


def cached_parse(path: Path, cache: Path | None, salt: str, parse) -> tuple[np.ndarray, list[Issue], dict]:
    """`parse(path, bytes) -> (array, issues, info)` through a cache keyed by the file's content hash and `salt`
    (what else the result depends on): an edited or replaced file is never stale. Each entry carries a checksum
    of its array, checked on load: a damaged entry is parsed again (and said once)."""
    data = path.read_bytes()
    if cache is None:
        return parse(str(path), data)
    key = hashlib.sha1(data + salt.encode()).hexdigest()
    npy, meta = cache / f"{key}.npy", cache / f"{key}.json"
    if npy.exists() and meta.exists():
        try:
            rec = json.loads(meta.read_text())
            issues = [Issue(str(path), i["line"], i["message"], i["action"]) for i in rec["issues"]]
            arr = np.load(npy)
            if rec["sha1"] == checksum(arr):
                return arr, issues, rec["info"]
            warn_once(f"surgformer: damaged parse cache entry {npy} (checksum differs): {path} parsed again")
        except (OSError, ValueError, KeyError, TypeError):
            pass  # unreadable cache entry (or one from before checksums): parse again and overwrite
    arr, issues, info = parse(str(path), data)
    try:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f".{key}.{os.getpid()}.tmp.npy"
        np.save(tmp, arr)
        os.replace(tmp, npy)
        atomic_write_text(meta, json.dumps({"issues": [{"line": i.line, "message": i.message, "action": i.action}
                                                       for i in issues], "info": info, "sha1": checksum(arr)}))
    except OSError as e:
        warn_once(f"surgformer: cannot write parse cache {cache} ({e.strerror or e}): files are parsed each time",
                  key=str(cache))
    return arr, issues, info


def checksum(arr: np.ndarray) -> str:
    return hashlib.sha1(f"{arr.dtype}{arr.shape}".encode() + np.ascontiguousarray(arr).tobytes()).hexdigest()


_WARNED: set[str] = set()


def warn_once(message: str, key: str | None = None) -> None:
    """A warning said once per process (per `key`, default the message): not once per file of a task."""
    if (key or message) not in _WARNED:
        _WARNED.add(key or message)
        warnings.warn(message, stacklevel=3)
