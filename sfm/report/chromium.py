"""Load a report page in headless Chromium: its console messages, its DOM after the scripts ran, a screenshot.

Debian's ``chromium`` (``scripts/install.sh`` installs it) is run as a subprocess, with a fresh
profile folder per call::

    chromium --headless=new --no-sandbox --disable-gpu --enable-logging=stderr --v=0
             --virtual-time-budget=MS --dump-dom file:///...   (or --screenshot=PNG --window-size=W,H)

Chromium logs every message a page writes to its console (``console.log/warn/error``, uncaught
exceptions) as a line ``[...:INFO:CONSOLE:line] "message", source: url (line)`` on stderr;
:func:`load_page` collects those lines. A report page writes nothing to its console, so any such
line is an error of the page.

Make the screenshots of ``docs/``::

    python -m sfm.report.chromium OUT_DIR/report.html docs/compare_fountain_sample.png --width 1200 --colors 128
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

#: Executables tried, in order.
CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
_CONSOLE = re.compile(r":CONSOLE(?:[:(]\d+\)?)?\]|Uncaught ")
_STATUS = re.compile(r'<div id="render-status"([^>]*)>')
_ATTR = re.compile(r'data-([a-z]+)="([^"]*)"')


class ChromiumError(RuntimeError):
    """Chromium is missing or could not load the page; the message says why."""


@dataclass(frozen=True)
class PageLoad:
    """A page as headless Chromium left it.

    Attributes
    ----------
    dom : the serialized DOM after the page's scripts ran (``--dump-dom``)
    console : the console lines Chromium logged (messages and uncaught errors)
    status : the ``data-*`` attributes of ``#render-status`` (empty if the page has none or
        its script did not run)
    """

    dom: str
    console: list[str]
    status: dict[str, str]


def find_chromium() -> str | None:
    """The path of a Chromium executable, or None."""
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    exe = find_chromium()
    if exe is None:
        raise ChromiumError(f"no Chromium executable found (tried {', '.join(CANDIDATES)}); "
                            "on Debian: apt-get install chromium (scripts/install.sh does it)")
    with tempfile.TemporaryDirectory(prefix="sfm-chromium-") as profile:
        cmd = [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run", "--no-default-browser-check",
               "--disable-extensions", "--hide-scrollbars", f"--user-data-dir={profile}", "--enable-logging=stderr",
               "--v=0", *args]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise ChromiumError(f"{exe} did not finish within {timeout:g} s") from None
        except OSError as exc:
            raise ChromiumError(f"{exe} cannot be started: {exc}") from None
    if proc.returncode != 0:
        tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
        raise ChromiumError(f"{exe} exited with code {proc.returncode}: {tail}")
    return proc


def load_page(page: str | Path, budget_ms: int = 5000, timeout: float = 90.0) -> PageLoad:
    """Load a local HTML file, let its scripts run (virtual time ``budget_ms``), return its DOM and console."""
    url = Path(page).resolve().as_uri()
    proc = _run([f"--virtual-time-budget={int(budget_ms)}", "--dump-dom", url], timeout)
    if "<html" not in proc.stdout.lower():
        raise ChromiumError(f"Chromium returned no DOM for {url}")
    console = [line for line in proc.stderr.splitlines() if _CONSOLE.search(line)]
    m = _STATUS.search(proc.stdout)
    status = dict(_ATTR.findall(m.group(1))) if m else {}
    return PageLoad(proc.stdout, console, status)


def screenshot(page: str | Path, png: str | Path, width: int = 1200, height: int | None = None,
               timeout: float = 90.0) -> Path:
    """A PNG of the whole page at ``width`` CSS pixels (the height from the page's status, else 3000)."""
    if height is None:
        status = load_page(page, timeout=timeout).status
        height = int(status.get("height", "3000") or 3000) + 16
    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    _run([f"--screenshot={png}", f"--window-size={int(width)},{int(height)}", "--virtual-time-budget=5000",
          Path(page).resolve().as_uri()], timeout)
    if not png.is_file():
        raise ChromiumError(f"Chromium wrote no screenshot {png}")
    return png


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Screenshot of a report page in headless Chromium.")
    parser.add_argument("page", type=Path)
    parser.add_argument("png", type=Path)
    parser.add_argument("--width", type=int, default=1200, help="page width, CSS pixels (default 1200)")
    parser.add_argument("--colors", type=int, default=0,
                        help="store the PNG with a palette of this many colours (smaller files; default: full colour)")
    args = parser.parse_args(argv)
    try:
        load = load_page(args.page)
        if load.console:
            print("console messages:\n" + "\n".join(load.console), file=sys.stderr)
        screenshot(args.page, args.png, args.width, int(load.status.get("height", "3000")) + 16)
        if args.colors:
            from PIL import Image

            with Image.open(args.png) as im:
                palette = im.convert("RGB").quantize(colors=args.colors, method=Image.Quantize.MEDIANCUT,
                                                     dither=Image.Dither.NONE)
            palette.save(args.png, optimize=True)
    except ChromiumError as exc:
        print(f"sfm.report.chromium: error: {exc}", file=sys.stderr)
        return 2
    print(args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
