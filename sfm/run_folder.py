"""The output folder of a run: one run at a time, leftovers of killed runs removed, outputs as a set.

- **One run at a time.** A run holds a lock on ``OUT_DIR/.sfm-lock`` (a POSIX record lock: the
  kernel drops it when the process ends, however it ends, and forked worker processes do not
  inherit it); a second run into the same folder stops with a clear error instead of mixing its
  files with the first's.
- **Leftovers.** A run killed with SIGKILL (or by the out-of-memory killer, or a power cut) leaves
  its scratch folder (``.sfm-scratch-*``) and perhaps temporary files of an atomic write. Each
  scratch folder holds a lock file of its own, locked while its run lives; the next run removes
  every scratch folder whose lock nobody holds, in the output folder and in ``--scratch DIR``,
  and, holding the output folder's lock, the temporary files there.
- **Outputs as one set.** The outputs (``sparse/``, ``points.ply``, ``report.json``) are written
  into a hidden staging folder and moved into place together at the end; an output of an earlier
  run that the new one does not produce (``points.ply`` of a run that made no model) is removed,
  so that a folder never mixes two runs' results. A run that fails leaves the earlier outputs as
  they were.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterable

from sfm.inputs import InputError

log = logging.getLogger("sfm")

#: The outputs of ``sfm reconstruct`` that are replaced as one set.
OUTPUT_NAMES = ("sparse", "points.ply", "report.json")
LOCK_NAME = ".sfm-lock"
SCRATCH_PREFIX = ".sfm-scratch-"
STAGING_PREFIX = ".sfm-out-"
#: A scratch folder without a lock file is taken for a leftover once it is this old (seconds): a
#: run creates the lock file right after the folder.
UNLOCKED_SCRATCH_AGE = 600.0
#: Temporary names of :func:`sfm.io_utils.atomic_path` and of the staging, in an output folder.
_TEMP_PATTERNS = (".sparse.*.tmp", ".sparse.old-*", STAGING_PREFIX + "*", ".*.tmp-*")


class FolderLock:
    """An exclusive lock on a file, held until :meth:`release` (or the process's end)."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self._fd = path, fd

    @classmethod
    def acquire(cls, path: str | os.PathLike, what: str) -> "FolderLock":
        """Lock ``path`` (created if needed); :class:`InputError` naming ``what`` when another
        process holds it. The file is removed again by :meth:`release`; a lock taken on a file
        that was removed meanwhile is taken again on the new one."""
        path = Path(path)
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise InputError(f"{path.parent}: cannot create the lock file {path.name} "
                                 f"({exc.strerror or exc})") from None
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
                os.close(fd)
                raise InputError(f"{path.parent}: another sfm run (process {holder}) is using this {what}; "
                                 f"wait for it to end or choose another folder") from None
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the holder removed it between our open and our lock: again
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(path, fd)

    def release(self) -> None:
        """Remove the lock file and give up the lock."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            os.close(self._fd)
            self._fd = None


def _unlocked(folder: Path) -> bool:
    """Whether the scratch folder ``folder`` belongs to no living run (its lock file is not held)."""
    lock = folder / LOCK_NAME
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        try:
            return time.time() - folder.stat().st_mtime > UNLOCKED_SCRATCH_AGE
        except OSError:
            return False
    except OSError:
        return False
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def remove_stale_scratch(parent: str | os.PathLike, keep: Iterable[Path] = ()) -> list[str]:
    """Remove the scratch folders in ``parent`` that no living run holds (except ``keep``); their names."""
    parent, keep = Path(parent), {Path(k) for k in keep}
    removed = []
    try:
        candidates = [p for p in parent.iterdir() if p.name.startswith(SCRATCH_PREFIX) and p.is_dir()]
    except OSError:
        return removed
    for folder in candidates:
        if folder not in keep and _unlocked(folder):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder.name)
    if removed:
        log.info("%s: removed %d scratch folder(s) of earlier runs that did not end: %s", parent, len(removed),
                 ", ".join(removed))
    return removed


def remove_stale_temporaries(folder: str | os.PathLike, keep: Iterable[str] = ()) -> list[str]:
    """Remove temporary files and folders of earlier runs' atomic writes in ``folder`` (whose lock
    the caller holds), except the names ``keep``; their names."""
    folder, keep = Path(folder), set(keep)
    removed = []
    seen = set()
    for pattern in _TEMP_PATTERNS:
        for p in folder.glob(pattern):
            if p.name in keep or p.name in seen or p.name.startswith(SCRATCH_PREFIX) or p.name == LOCK_NAME:
                continue
            if _owner_alive(p.name):
                continue
            seen.add(p.name)
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p.name)
    if removed:
        log.info("%s: removed %d temporary file(s) of earlier runs: %s", folder, len(removed), ", ".join(removed))
    return removed


def _owner_alive(name: str) -> bool:
    """Whether a temporary name that ends in ``-<pid>`` (the log of a running ``sfm reconstruct``)
    belongs to a living process."""
    head, _, pid = name.rpartition("-")
    if not head or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def new_scratch(parent: str | os.PathLike) -> tuple[Path, FolderLock]:
    """A fresh scratch folder in ``parent`` and the lock that marks it as in use."""
    folder = Path(tempfile.mkdtemp(prefix=SCRATCH_PREFIX, dir=parent))
    return folder, FolderLock.acquire(folder / LOCK_NAME, "scratch folder")


def new_staging(out: str | os.PathLike) -> Path:
    """A fresh hidden folder in ``out`` to write the outputs into before :func:`publish`."""
    return Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out))


def publish(staging: Path, out: Path, names: Iterable[str] = OUTPUT_NAMES) -> None:
    """Move the outputs ``names`` from ``staging`` into ``out``, replacing the earlier ones (a file
    by an atomic rename, a folder by two renames in a row); an earlier output that ``staging`` does
    not hold is removed. ``staging`` is removed at the end."""
    old = staging / ".old"
    old.mkdir()
    names = list(names)
    published = set()
    for name in names:
        new, target = staging / name, out / name
        if not new.exists():
            continue
        published.add(name)
        if new.is_dir() and (target.exists() or target.is_symlink()):
            os.replace(target, old / name)
        os.replace(new, target)
    for name in names:
        target = out / name
        if name not in published and (target.exists() or target.is_symlink()):
            if target.is_dir() and not target.is_symlink():
                os.replace(target, old / name)
            else:
                target.unlink()
    shutil.rmtree(staging, ignore_errors=True)
