"""Stopping a run: SIGTERM and Ctrl-C end the worker processes and remove the scratch folder, and a
worker whose parent dies exits by itself (:mod:`sfm.processes`)."""

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from datasets import FOUNTAIN_SAMPLE
from sfm.processes import Terminated, end_pool, interruption, signals_as_exceptions

ROOT = Path(__file__).resolve().parents[1]
CAMERA = FOUNTAIN_SAMPLE / "cameras.txt"
GONE_TIMEOUT = 30.0  # generous: the workers are normally gone well within a second

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds processes through /proc")


@pytest.fixture()
def leftovers():
    """A list to put process ids in: those still running at the end of the test are killed."""
    pids: list[int] = []
    yield pids
    for pid in pids:
        if _alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def _env() -> dict:
    """The environment of a child Python that imports this working tree's ``sfm``."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def _state(pid: int) -> str | None:
    """The process state letter of ``pid`` (None if there is no such process)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()[0]


def _alive(pid: int) -> bool:
    """``pid`` runs (a zombie waiting for its reaper counts as gone)."""
    return _state(pid) not in (None, "Z", "X")


def _children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (``/proc/*/stat``; ``task/*/children`` is not always there)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
            out.append(int(stat.parent.name))
    return sorted(out)


def _wait_gone(pids: list[int], timeout: float = GONE_TIMEOUT) -> list[int]:
    deadline = time.monotonic() + timeout
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _signal_mask(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1], 16)
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def _start_run(tmp_path: Path):
    """``sfm reconstruct --workers 2`` of three sample images in its own session (as from a terminal:
    SIGINT raises KeyboardInterrupt even where the test runner ignores it), once it matches pairs.
    Returns the process, its two workers, the output folder and the stderr file."""
    images = tmp_path / "images"
    images.mkdir()
    for name in ("0002.jpg", "0003.jpg", "0004.jpg"):
        shutil.copy(FOUNTAIN_SAMPLE / "images" / name, images / name)
    out = tmp_path / "out"
    err_path = tmp_path / "stderr.txt"
    launcher = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                "from sfm.cli import main; sys.exit(main(sys.argv[1:]))")
    args = ["reconstruct", str(images), "-o", str(out), "--camera", str(CAMERA), "--workers", "2", "-q"]
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-c", launcher, *args], cwd=ROOT, env=_env(),
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while time.monotonic() < deadline:  # the workers busy matching (several seconds of work)
            workers = _children(proc.pid)
            if "pairs ..." in err_path.read_text() and len(workers) >= 2:
                break
            assert proc.poll() is None, err_path.read_text()
            time.sleep(0.05)
        else:
            raise AssertionError(f"the run did not reach the pairs with 2 workers: {err_path.read_text()}")
        assert list(out.glob(".sfm-scratch-*")), "no scratch folder during the run"
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, workers, out, err_path


@linux_only
@pytest.mark.parametrize("signum, code, what", [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGINT, 130, "Ctrl-C")])
def test_signal_ends_the_workers_and_removes_the_scratch_folder(tmp_path, leftovers, signum, code, what):
    proc, workers, out, err_path = _start_run(tmp_path)
    leftovers += workers
    for pid in workers:  # Ctrl-C is for the parent alone; SIGTERM kills a worker
        assert _signal_mask(pid, "SigIgn") & (1 << (signal.SIGINT - 1))
        assert not _signal_mask(pid, "SigCgt") & (1 << (signal.SIGTERM - 1))
    if signum == signal.SIGINT:
        os.killpg(proc.pid, signum)  # Ctrl-C in a terminal: the whole process group
    else:
        os.kill(proc.pid, signum)  # kill PID: the main process alone
    try:
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = err_path.read_text()
    assert rc == code, err
    assert _wait_gone(workers) == []
    assert not list(out.glob(".sfm-scratch-*"))
    assert err.strip().splitlines()[-1] == f"sfm: interrupted ({what})"
    assert "Traceback" not in err
    assert (out / "reconstruct.log").exists() and not list(out.glob(".reconstruct.log*"))
    assert not (out / "report.json").exists()


@linux_only
def test_workers_exit_when_the_main_process_is_killed(tmp_path, leftovers):
    proc, workers, out, _ = _start_run(tmp_path)
    leftovers += workers
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert _wait_gone(workers) == []


_WATCHDOG_SCRIPT = textwrap.dedent("""
    import sys, time
    import sfm.processes
    if sys.argv[1] == "watchdog":  # the watchdog alone, without Linux's parent-death signal
        sfm.processes._die_with_parent = lambda: None
    from sfm.reconstruct import _own_pool
    pool, _ = _own_pool(2)
    futures = [pool.submit(time.sleep, 300) for _ in range(4)]
    print(" ".join(map(str, pool._processes)), flush=True)
    time.sleep(300)
""")


@linux_only
def test_watchdog_ends_orphaned_workers(leftovers):
    proc = subprocess.Popen([sys.executable, "-c", _WATCHDOG_SCRIPT, "watchdog"], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        workers = [int(p) for p in proc.stdout.readline().split()]
        leftovers += workers
        assert len(workers) == 2 and all(_alive(p) for p in workers)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        assert _wait_gone(workers) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


_INTERRUPT_SCRIPT = textwrap.dedent("""
    import os, signal, sys, threading, time
    from sfm.processes import Terminated, end_pool, signals_as_exceptions
    from sfm.reconstruct import _own_pool
    pool, _ = _own_pool(2)
    futures = [pool.submit(time.sleep, 300) for _ in range(6)]  # running and pending tasks
    print(" ".join(map(str, pool._processes)), flush=True)
    threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM)).start()
    try:
        with signals_as_exceptions():
            try:
                for f in futures:
                    f.result()
            finally:
                end_pool(pool)
    except Terminated:
        print("terminated", flush=True)
        sys.exit(143)
""")


@linux_only
def test_interrupt_while_waiting_on_futures_does_not_hold_up_the_exit(leftovers):
    """The exception raised in the main process while it waits on futures: the workers are
    terminated and the executor's management thread does not keep the interpreter from exiting
    (the tasks would run for 5 minutes)."""
    proc = subprocess.Popen([sys.executable, "-c", _INTERRUPT_SCRIPT], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = out.split("\n")
    workers = [int(p) for p in lines[0].split()]
    leftovers += workers
    assert proc.returncode == 143 and lines[1] == "terminated", err
    assert len(workers) == 2 and _wait_gone(workers) == []
    assert "Traceback" not in err


def test_end_pool_shuts_down_normally_and_terminates_on_an_exception():
    from sfm.reconstruct import _own_pool

    pool, _ = _own_pool(2)
    assert pool.submit(abs, -3).result() == 3
    processes = list(pool._processes.values())
    end_pool(pool)
    assert [p.exitcode for p in processes] == [0, 0]  # left by themselves

    pool, _ = _own_pool(2)
    futures = [pool.submit(time.sleep, 300) for _ in range(4)]
    processes = list(pool._processes.values())
    with pytest.raises(ValueError):
        try:
            raise ValueError("a failed run")
        finally:
            end_pool(pool)
    assert all(p.exitcode is not None and p.exitcode < 0 for p in processes)  # terminated by a signal
    assert all(f.done() for f in futures)


def test_sigterm_as_an_exception_for_the_duration():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated):
        with signals_as_exceptions():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(30)  # interrupted at once
    assert signal.getsignal(signal.SIGTERM) == before
    assert interruption(Terminated()) == ("SIGTERM", 143)
    assert interruption(KeyboardInterrupt()) == ("Ctrl-C", 130)
    assert interruption(ValueError()) is None
