"""Writing files so that nothing is ever half-written: a temporary name, then a rename.

A reader sees either the old file or the complete new one. Files get the usual permissions
(``0o666`` less the process umask), not the private ones of a temporary file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def _proc_umask() -> int | None:
    """The process umask from the ``Umask:`` line of ``/proc/self/status`` (Linux 4.7 and later),
    read without changing it; None where there is no such line."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _umask_by_setting() -> int:
    """The umask by setting it and setting it back. Another thread creating a file in between
    would get the temporary mask, so this is done once, at import (see :func:`_umask`); the
    temporary mask is the strict ``0o077`` (such a file would be private, not world-writable)."""
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


#: The umask as last read: from ``/proc`` where it can be, else at import (when no other thread
#: of ours writes files yet).
_UMASK = _proc_umask()
_UMASK_FROM_PROC = _UMASK is not None
if _UMASK is None:
    _UMASK = _umask_by_setting()


def _umask() -> int:
    """The process umask, never changed to read it (threads may be writing files meanwhile, as
    ``sfm undistort``'s do): on Linux read afresh from ``/proc/self/status`` each time, elsewhere
    the value at import (a later ``os.umask`` call of the program is then not seen)."""
    global _UMASK
    if _UMASK_FROM_PROC:
        mask = _proc_umask()
        if mask is not None:
            _UMASK = mask
    return _UMASK


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``.

    The temporary name ends with ``path``'s own suffix (writers that choose the format by the
    extension, like Open3D's, see the right one).

    With ``directory=True`` the temporary path is a fresh folder that replaces ``path`` (an
    existing folder of that name is removed only once the new one is complete). On an
    exception the temporary file or folder is removed and ``path`` is left as it was.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    if directory:
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
        os.chmod(tmp, 0o777 & ~_umask())
    else:
        fd, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.tmp-", suffix=target.suffix)
        os.close(fd)
        tmp = Path(name)
        os.chmod(tmp, 0o666 & ~_umask())
    try:
        yield tmp
        if directory:
            old = None
            if target.exists():
                old = target.parent / f".{target.name}.old-{os.getpid()}"
                os.replace(target, old)
            os.replace(tmp, target)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        if directory:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through :func:`atomic_path`, flushed to disk."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
