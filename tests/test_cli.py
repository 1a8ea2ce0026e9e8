"""The command line: a correct run and clear messages for bad input."""

import json

import numpy as np
import pytest

from sfm.cli import main
from sfm.geometry.camera import write_cameras_txt
from sfm.geometry.rigid import Rigid3, rotation_angle_deg
from sfm.synthetic import make_pair


@pytest.fixture()
def pair_files(tmp_path):
    pair = make_pair("general", 200, noise_px=0.5, outlier_fraction=0.2, rng=3)
    matches = tmp_path / "matches.txt"
    np.savetxt(matches, np.hstack([pair.x1, pair.x2]), header="x1 y1 x2 y2")
    cams = tmp_path / "cameras.txt"
    write_cameras_txt(cams, {1: pair.camera})
    return pair, matches, cams


def test_two_view_prints_the_pose(pair_files, capsys):
    pair, matches, cams = pair_files
    assert main(["two-view", str(matches), "--camera", str(cams), "--max-error", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["decision"] == "essential" and report["correspondences"] == 200
    assert 150 <= report["inliers"] <= 170  # 160 true inliers
    pose = Rigid3.from_quaternion(report["cam2_from_cam1"]["quaternion_wxyz"], report["cam2_from_cam1"]["translation"])
    assert rotation_angle_deg(pose.rotation, pair.cam2_from_cam1.rotation) < 0.2


@pytest.mark.parametrize(
    "content, message",
    [("1 2 3\n", "expected 4 numbers"), ("1 2 3 x\n", "not a number"), ("1 2 3 4\n" * 3, "3 correspondences"),
     ("1 2 3 nan\n" * 6, "NaN or infinite")],
)
def test_bad_matches_file(tmp_path, pair_files, capsys, content, message):
    _, _, cams = pair_files
    bad = tmp_path / "bad.txt"
    bad.write_text(content)
    assert main(["two-view", str(bad), "--camera", str(cams)]) == 2
    err = capsys.readouterr().err
    assert "bad.txt" in err and message in err and "Traceback" not in err


def test_bad_camera_file(tmp_path, pair_files, capsys):
    _, matches, _ = pair_files
    assert main(["two-view", str(matches), "--camera", str(tmp_path / "missing.txt")]) == 2
    assert "missing.txt: no such file" in capsys.readouterr().err
    bad = tmp_path / "cameras.txt"
    bad.write_text("1 PINHOLE 640 480 -800 800 320 240\n")
    assert main(["two-view", str(matches), "--camera", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "cameras.txt:1" in err and "focal" in err


def test_unreadable_matches(tmp_path, pair_files, capsys):
    _, _, cams = pair_files
    binary = tmp_path / "image.jpg"
    binary.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00\x01\x01\x00\xff\xfe")
    assert main(["two-view", str(binary), "--camera", str(cams)]) == 2
    assert "image.jpg" in capsys.readouterr().err
    assert main(["two-view", str(tmp_path / "none.txt"), "--camera", str(cams)]) == 2
    assert "none.txt: cannot read" in capsys.readouterr().err


def test_reconstruct_order_option(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reconstruct", str(tmp_path), "-o", str(tmp_path / "out"), "--order", "random"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--order" in err and "'name', 'overlap', 'auto'" in err
    with pytest.raises(SystemExit) as exc:
        main(["reconstruct", "-h"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--order {name,overlap,auto}" in out
