"""Atomic writes: complete or untouched, with ordinary permissions."""

import os
import stat

import pytest

from sfm.io_utils import atomic_path, write_text_atomic


def test_text_is_written_with_ordinary_permissions(tmp_path):
    target = tmp_path / "a" / "report.json"
    write_text_atomic(target, '{"x": 1}')
    assert target.read_text() == '{"x": 1}'
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in target.parent.iterdir()] == ["report.json"]


def test_failure_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "model.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["model.txt"]


def test_directory_replaced_only_when_complete(tmp_path):
    target = tmp_path / "sparse"
    target.mkdir()
    (target / "old.bin").write_text("old")
    with pytest.raises(ValueError):
        with atomic_path(target, directory=True) as tmp:
            (tmp / "cameras.bin").write_text("new")
            raise ValueError("broken")
    assert [p.name for p in target.iterdir()] == ["old.bin"]
    with atomic_path(target, directory=True) as tmp:
        (tmp / "cameras.bin").write_text("new")
    assert [p.name for p in target.iterdir()] == ["cameras.bin"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]
