"""Run a command and report the peak memory of its whole process tree.

    python tools/peak_memory.py [--interval S] [--json-out FILE] -- COMMAND [ARGS...]

Every ``interval`` seconds the tree of the command (it and all its descendants, such as the worker
processes of ``sfm reconstruct --workers N``) is read from ``/proc``: the sum of the processes'
proportional set sizes (PSS: pages shared between processes, such as the memory a forked worker
inherits, are divided among them, so the sum is the tree's real share of memory; file-backed pages
of memory-mapped files count while they are resident), the same sum of their anonymous pages
only (``Pss_Anon``: the part the kernel cannot drop under pressure, as it can the clean pages of a
mapped file; arrays computed or decoded in a process, and what a forked worker inherits) and the
largest single resident set (RSS). Prints one JSON line at the end:
``{"command": [...], "returncode": n, "seconds": ..., "peak_pss_mb": ..., "peak_anon_mb": ...,
"peak_rss_max_mb": ..., "peak_processes": n, "samples": n}``. Linux only
(``/proc/<pid>/smaps_rollup``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _tree(pid: int) -> list[int]:
    todo, seen = [pid], []
    while todo:
        p = todo.pop()
        seen.append(p)
        todo += _children(p)
    return seen


def _memory_kb(pid: int) -> tuple[int, int, int]:
    """(PSS, PSS of the anonymous pages, RSS) of one process in kB, zeros once it is gone."""
    pss = anon = rss = 0
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = int(line.split()[1])
            elif line.startswith("Pss_Anon:"):
                anon = int(line.split()[1])
            elif line.startswith("Rss:"):
                rss = int(line.split()[1])
    except (OSError, ValueError):
        return 0, 0, 0
    return pss, anon, rss


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--interval", type=float, default=0.2, help="seconds between samples (default 0.2)")
    ap.add_argument("--json-out", type=Path, help="append the JSON line to this file too")
    ap.add_argument("--trace", type=Path, help="write every sample here: seconds, then PSS_Anon MB per process")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        ap.error("no command given (put it after --)")
    if not Path("/proc/self/smaps_rollup").exists():
        print("peak_memory: needs Linux's /proc/<pid>/smaps_rollup", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    proc = subprocess.Popen(command)
    peak_pss = peak_anon = peak_rss = peak_n = samples = 0
    trace = open(args.trace, "w") if args.trace is not None else None
    while proc.poll() is None:
        pids = _tree(proc.pid)
        sizes = [_memory_kb(p) for p in pids]
        if trace is not None:
            trace.write(f"{time.perf_counter() - t0:.2f} " + " ".join(f"{p}:{s[1] / 1024:.0f}" for p, s in zip(pids, sizes)) + "\n")
        peak_pss = max(peak_pss, sum(s[0] for s in sizes))
        peak_anon = max(peak_anon, sum(s[1] for s in sizes))
        peak_rss = max(peak_rss, max((s[2] for s in sizes), default=0))
        peak_n = max(peak_n, sum(1 for s in sizes if s[2] > 0))
        samples += 1
        time.sleep(args.interval)
    if trace is not None:
        trace.close()
    line = {"command": command, "returncode": proc.returncode, "seconds": round(time.perf_counter() - t0, 2),
            "peak_pss_mb": round(peak_pss / 1024, 1), "peak_anon_mb": round(peak_anon / 1024, 1), "peak_rss_max_mb": round(peak_rss / 1024, 1),
            "peak_processes": peak_n, "samples": samples}
    text = json.dumps(line)
    print(text, flush=True)
    if args.json_out is not None:
        with open(args.json_out, "a") as fh:
            fh.write(text + "\n")
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
