"""Input checks of a reconstruction: clear errors before any work."""

import os

import numpy as np
import pytest
from PIL import Image as PILImage

from sfm.geometry.camera import Camera
from sfm.inputs import (InputError, check_camera_fits, exif_focal_px, initial_camera, list_images,
                        prepare_output_folder, read_known_cameras)


def test_list_images_sorted_and_skips_others(tmp_path):
    for name in ("b.jpg", "a.PNG", "notes.txt", ".hidden.jpg"):
        (tmp_path / name).write_bytes(b"x")
    found = list_images(tmp_path)
    assert [p.name for p in found.images] == ["a.PNG", "b.jpg"]
    assert [p.name for p in found.skipped] == ["notes.txt"]


@pytest.mark.parametrize("setup, message", [("missing", "no such folder"), ("file", "not a folder"),
                                            ("empty", "it is empty"), ("text", "none with an image ending")])
def test_list_images_errors(tmp_path, setup, message):
    target = tmp_path / "imgs"
    if setup == "file":
        target.write_text("x")
    elif setup in ("empty", "text"):
        target.mkdir()
        if setup == "text":
            (target / "readme.md").write_text("x")
    with pytest.raises(InputError, match=message) as err:
        list_images(target)
    assert "imgs" in str(err.value)


def test_focal_from_exif_35mm(tmp_path):
    path = tmp_path / "a.jpg"
    exif = PILImage.Exif()
    exif.get_ifd(0x8769)[0xA405] = 43
    PILImage.fromarray(np.zeros((300, 200, 3), np.uint8)).save(path, exif=exif)
    f, source = exif_focal_px(path, 200, 300)
    assert f == pytest.approx(43 / 36 * 300) and "35mm" in source.replace(" ", "").replace("In35mmFilm", "35mm")
    cam, _ = initial_camera(path, 200, 300)
    assert cam.model == "SIMPLE_RADIAL" and cam.params[0] == pytest.approx(43 / 36 * 300)


def test_focal_fallback(tmp_path):
    path = tmp_path / "a.png"
    PILImage.fromarray(np.zeros((30, 40), np.uint8)).save(path)
    cam, source = initial_camera(path, 40, 30)
    assert cam.params[0] == pytest.approx(48.0) and "1.2" in source
    np.testing.assert_allclose(cam.principal_point, [19.5, 14.5])


def test_cameras_file_errors_and_fit(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_known_cameras(tmp_path / "cameras.txt")
    bad = tmp_path / "cameras.txt"
    bad.write_text("1 PINHOLE 640 480 800 800 320\n")
    with pytest.raises(InputError, match="cameras.txt:1"):
        read_known_cameras(bad)
    cam = Camera.pinhole(800, 800, 319.5, 239.5, 640, 480)
    check_camera_fits(cam, tmp_path / "x.jpg", 640, 480, bad)
    with pytest.raises(InputError, match="640x480 images, but x.jpg is 1024x768"):
        check_camera_fits(cam, tmp_path / "x.jpg", 1024, 768, bad)


def test_output_folder(tmp_path):
    assert prepare_output_folder(tmp_path / "out" / "deep").is_dir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder|cannot create"):
        prepare_output_folder(tmp_path / "file")
    with pytest.raises(InputError, match="cannot create the output folder"):
        prepare_output_folder(tmp_path / "file" / "sub")
    if os.geteuid() != 0:  # root can write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(InputError, match="cannot write"):
            prepare_output_folder(ro)
