"""Worker processes that end with their run, and a run that ends cleanly on SIGTERM or Ctrl-C.

* :func:`worker_init` is the initializer of our own worker processes (``sfm.reconstruct._own_pool``):
  BLAS at one thread (:func:`sfm.orientation.block.one_blas_thread`), SIGINT ignored (Ctrl-C in a
  terminal reaches the whole process group; the parent handles it and ends the workers), SIGTERM
  back at its default (a forked worker inherits the parent's handler, which would turn it into an
  exception the worker reports instead of dying), and a watchdog thread that ends the worker as
  soon as its parent process is gone (killed with SIGKILL, say). On Linux the worker also asks
  for SIGKILL when its parent dies (``PR_SET_PDEATHSIG``), which reaches a worker busy in C code
  that holds the GIL; that signal follows the parent *thread* that forked the worker, so it is
  only asked for when that was the parent's main thread, and the watchdog remains the robust part.
* :func:`end_pool` ends a pool of ours in a ``finally``: the usual shutdown after a normal end,
  :func:`terminate_pool` (the pending tasks cancelled, the workers killed at once) when an
  exception (KeyboardInterrupt, :class:`Terminated`, any error) is on its way out.
* :func:`signals_as_exceptions` (used by the CLI) turns SIGTERM into :class:`Terminated` in the
  main thread for its duration, so that the ``finally`` blocks run (pool ended, scratch folder
  removed, log file closed); :func:`interruption` gives the CLI's message and exit code.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Iterator

from sfm.orientation.block import one_blas_thread

log = logging.getLogger("sfm")

#: Seconds between two looks of a worker's watchdog at its parent process.
WATCHDOG_INTERVAL = 0.5
#: Exit status of a worker whose parent is gone.
ORPHAN_EXIT = 1
_PR_SET_PDEATHSIG = 1


class Terminated(BaseException):
    """SIGTERM received by the main process (see :func:`signals_as_exceptions`).

    A ``BaseException``, like ``KeyboardInterrupt``: ``except Exception`` does not stop it.
    """

    signum = signal.SIGTERM


def interruption(exc: BaseException) -> tuple[str, int] | None:
    """``(what, exit code)`` of an interruption: ``("Ctrl-C", 130)`` for KeyboardInterrupt,
    ``("SIGTERM", 143)`` for :class:`Terminated` (128 + the signal's number); None otherwise."""
    if isinstance(exc, KeyboardInterrupt):
        return "Ctrl-C", 128 + signal.SIGINT
    if isinstance(exc, Terminated):
        return "SIGTERM", 128 + signal.SIGTERM
    return None


#: Modules that install a SIGTERM handler of their own (C level) when imported: pycolmap (glog's
#: failure signal handler, which prints a stack dump and kills the process without any cleanup).
#: :func:`signals_as_exceptions` imports them before it installs its handler.
_OWN_SIGTERM_HANDLERS = ("pycolmap",)


def _raise_terminated(signum, frame) -> None:
    raise Terminated(f"signal {signum}")


@contextlib.contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """SIGTERM raises :class:`Terminated` in the main thread while the context is open; the
    previous handler is restored afterwards. Nothing happens outside the main thread (where no
    handler can be installed) or where SIGTERM is ignored (the caller asked for that). SIGINT is
    left to Python's own handler (KeyboardInterrupt; nothing where it was inherited ignored)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    for name in _OWN_SIGTERM_HANDLERS:  # their handler first, so that ours replaces it
        with contextlib.suppress(Exception):
            importlib.import_module(name)
    previous = signal.getsignal(signal.SIGTERM)
    if previous == signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


# ------------------------------------------------------------------------------------ workers


def worker_init() -> None:
    """Initializer of our worker processes (see the module docstring)."""
    one_blas_thread()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent = multiprocessing.parent_process()
    parent_pid = parent.pid if parent is not None and parent.pid else os.getppid()
    if sys.platform.startswith("linux") and isinstance(threading.current_thread(), threading._MainThread):
        _die_with_parent()
    if os.getppid() != parent_pid:  # gone already (before the death signal was asked for)
        os._exit(ORPHAN_EXIT)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="sfm-parent-watchdog", daemon=True).start()


def _die_with_parent() -> None:
    """SIGKILL when the parent (thread) dies: Linux's ``PR_SET_PDEATHSIG``; nothing if unavailable."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _watch_parent(parent_pid: int, interval: float = WATCHDOG_INTERVAL) -> None:
    """Exit this process at once when its parent is no longer ``parent_pid`` (the worker was
    adopted by init or a subreaper: its parent died)."""
    while True:
        time.sleep(interval)
        if os.getppid() != parent_pid:
            os._exit(ORPHAN_EXIT)


# ------------------------------------------------------------------------------------ ending a pool


def end_pool(pool: ProcessPoolExecutor, failed: bool | None = None) -> None:
    """End a pool of ours: :func:`terminate_pool` if ``failed`` (by default: an exception is being
    handled, as in a ``finally`` left by one), else the usual ``shutdown()`` (which waits for it)."""
    if failed is None:
        failed = sys.exc_info()[1] is not None
    if failed:
        terminate_pool(pool)
    else:
        pool.shutdown()


def terminate_pool(pool: ProcessPoolExecutor, timeout: float = 5.0) -> None:
    """Stop ``pool`` now: its pending tasks cancelled, its worker processes killed (SIGKILL: a
    worker holds nothing to clean up, its scratch files go with the parent's scratch folder, and
    a SIGTERM could meet a handler a library installed in it, such as pycolmap's, which prints a
    stack dump) and reaped, and its management thread let go (it ends once it sees the workers
    gone; it is joined for up to ``timeout`` seconds, so that it does not hold up the
    interpreter's exit). Never raises."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    try:
        pool.shutdown(wait=False, cancel_futures=True)
    except Exception as exc:  # noqa: BLE001 - ending is best effort
        log.debug("pool shutdown: %r", exc)
    for p in processes:
        with contextlib.suppress(Exception):
            p.kill()
    left = _wait_gone(processes, timeout)
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(0.1)
    if manager is not None and manager is not threading.current_thread():
        manager.join(timeout)
    log.debug("worker processes killed: %d (%s)", len(processes), f"{len(left)} still there" if left else "all gone")


def _wait_gone(processes: list, timeout: float) -> list:
    """The processes still running after waiting up to ``timeout`` seconds for them to end."""
    left = {}
    for p in processes:
        with contextlib.suppress(Exception):
            left[p.sentinel] = p
    deadline = time.monotonic() + timeout
    while left:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        try:
            ready = multiprocessing.connection.wait(list(left), remaining)
        except (OSError, ValueError):
            break
        for s in ready:
            left.pop(s, None)
    return list(left.values())
