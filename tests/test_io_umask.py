"""The umask of atomic writes is read without changing it: threads writing files (``sfm undistort``)
never see a mask changed under them, and the files keep the ordinary permissions."""

import os
import stat
import sys
import threading

import pytest

from sfm import io_utils
from sfm.io_utils import atomic_path, write_text_atomic

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the umask is read from /proc")


@pytest.fixture()
def umask_027():
    old = os.umask(0o027)
    yield
    os.umask(old)


def _forbid_umask(monkeypatch):
    def umask(mask):
        raise AssertionError("os.umask called after import")

    monkeypatch.setattr(os, "umask", umask)


@linux_only
def test_umask_read_without_setting_it(umask_027, monkeypatch):
    _forbid_umask(monkeypatch)
    assert io_utils._umask() == 0o027


@linux_only
def test_threads_write_with_ordinary_permissions(tmp_path, umask_027, monkeypatch):
    _forbid_umask(monkeypatch)
    errors: list[BaseException] = []

    def write(k: int) -> None:
        try:
            for i in range(40):
                write_text_atomic(tmp_path / f"t{k}" / f"{i}.txt", "x")
                with atomic_path(tmp_path / f"t{k}" / f"d{i}", directory=True) as tmp:
                    (tmp / "f").write_text("y")
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        assert io_utils._proc_umask() == 0o027  # never changed meanwhile
    for t in threads:
        t.join()
    assert errors == []
    modes = {stat.S_IMODE(p.stat().st_mode) for p in tmp_path.glob("t*/*.txt")}
    dirs = {stat.S_IMODE(p.stat().st_mode) for p in tmp_path.glob("t*/d*")}
    assert len(list(tmp_path.glob("t*/*.txt"))) == 160 and modes == {0o640}
    assert dirs == {0o750}
    assert not list(tmp_path.glob("t*/.*"))  # no temporary left


def test_umask_at_import_matches_the_process_umask():
    mask = os.umask(0o022)
    os.umask(mask)
    assert io_utils._umask() == mask
