"""Run folders: a lock held while a run uses its folder, a finished run never overwritten, and Hydra's record of
a job (.hydra/) kept as it was until the run is accepted, so a refused run leaves every file of the folder as it
found it."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from surgformer.errors import ConfigError


def is_rank_zero() -> bool:
    """The one process of a job that writes files (DDP ranks share the job folder)."""
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    return getattr(rank_zero_only, "rank", 0) == 0


class FolderInUse(ConfigError):
    """The run folder is held by another live run: refused, and nothing of that run's is touched."""


@contextmanager
def run_folder(out: Path, resuming: bool):
    """The run folder, held by a lock file while this run uses it: a folder in use by a live run is refused, and
    so is a folder that holds a finished run unless resuming it (ckpt_path=last)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"hydra.run.dir={out}: cannot create the run folder ({e.strerror or e})") from None
    if not is_rank_zero():  # DDP ranks 1.. share rank 0's folder and lock
        yield out
        return
    lock = out / ".lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            pid = _pid_in(lock)
            if pid is not None and pid != os.getpid() and _alive(pid):
                raise FolderInUse(f"{out} is in use by a live run (process {pid}; {lock}): choose another "
                                  "hydra.run.dir; nothing was written there") from None
            lock.unlink(missing_ok=True)  # a run that died without cleaning up
    else:
        raise ConfigError(f"{out}: cannot take the run folder's lock {lock}")
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        if (out / "metrics.json").exists() and not resuming:
            raise ConfigError(f"{out} holds a finished run (metrics.json): choose another hydra.run.dir, or add "
                              "ckpt_path=last to resume it; nothing was written there")
        for stale in ("failed.json", "skipped.json"):  # a sweep job's earlier verdict: this attempt replaces it
            (out / stale).unlink(missing_ok=True)
        yield out
    finally:
        lock.unlink(missing_ok=True)


PENDING = ".hydra-pending"  # hydra.output_subdir: where Hydra writes its record until the run is accepted


def accept_hydra(out: Path) -> None:
    """Hydra's record of this job (config, overrides) becomes the folder's .hydra: the run was accepted."""
    pending = out / PENDING
    if pending.is_dir():
        shutil.rmtree(out / ".hydra", ignore_errors=True)
        os.replace(pending, out / ".hydra")


def discard_hydra(out: Path) -> None:
    """A refused run's Hydra record goes: the folder's own .hydra stays as it was."""
    shutil.rmtree(out / PENDING, ignore_errors=True)


def _pid_in(lock: Path) -> int | None:
    try:
        return int(lock.read_text().strip() or "x")
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
