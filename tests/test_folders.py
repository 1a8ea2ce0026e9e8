"""Image folders as users have them: names, duplicates, damaged and odd files, several cameras,
earlier runs in the output folder. Each case through the command line: exit code, a message that
names the file, an entry in the report, never a traceback."""

import json
import os
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from datasets import FOUNTAIN_SAMPLE
from sfm.cli import main
from sfm.duplicates import DuplicateOptions, Fingerprint, find_duplicates, image_motion
from sfm.evaluation import evaluate_reconstruction
from sfm.geometry.camera import Camera, read_cameras_txt, write_cameras_txt
from sfm.inputs import InputError, assign_known_cameras, list_images, natural_key, read_camera_list
from sfm.run_folder import FolderLock, publish, remove_stale_scratch, remove_stale_temporaries

GT = pycolmap.Reconstruction(str(FOUNTAIN_SAMPLE / "gt"))
HALF = (512, 342)


def _half(name: str) -> np.ndarray:
    image = cv2.imread(str(FOUNTAIN_SAMPLE / "images" / name))
    return cv2.resize(image, HALF, interpolation=cv2.INTER_AREA)


def _half_camera(camera_id: int = 1) -> Camera:
    half = read_cameras_txt(FOUNTAIN_SAMPLE / "cameras.txt")[1].scaled(0.5)
    return Camera(half.model, *HALF, half.params, camera_id)


def _damage_jpeg(data: bytes, rng: np.random.Generator, count: int = 12) -> bytes:
    """``data`` with ``count`` bytes of its entropy-coded scan data (its last third) replaced."""
    sos = data.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big")
    end = data.rindex(b"\xff\xd9")
    out = bytearray(data)
    lo = start + 2 * (end - start) // 3
    for k in rng.choice(np.arange(lo, end - 2), count, replace=False):
        out[k] = int(rng.integers(0, 0xFF))  # never 0xFF: no marker is made
    return bytes(out)


def _run(capsys, *args):
    code = main(["reconstruct", *map(str, args), "-q"])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.err


# -- natural order, listing --------------------------------------------------------------------

def test_natural_order():
    names = ["img10.jpg", "img2.jpg", "IMG1.jpg", "r_10.png", "r_9.png", "img02.jpg", "a.jpg"]
    assert sorted(names, key=natural_key) == ["a.jpg", "IMG1.jpg", "img02.jpg", "img2.jpg", "img10.jpg",
                                              "r_9.png", "r_10.png"]


def test_listing_names_every_skipped_entry(tmp_path, monkeypatch):
    (tmp_path / "r_10.png").write_bytes(b"x")
    (tmp_path / "r_9.png").write_bytes(b"x")
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "folder.jpg").mkdir()
    (tmp_path / "gone.jpg").symlink_to(tmp_path / "nowhere.jpg")
    (tmp_path / "link.png").symlink_to(tmp_path / "r_9.png")
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".hidden.jpg").write_bytes(b"x")
    os.mkfifo(tmp_path / "pipe.png")
    locked = tmp_path / "locked.jpg"
    locked.write_bytes(b"x")
    locked.chmod(0)
    if os.geteuid() == 0:  # root reads anything: let the permission check see what a user would
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if str(p) == str(locked) else real(p, mode, **kw))
    found = list_images(tmp_path)
    assert [p.name for p in found.images] == ["link.png", "r_9.png", "r_10.png"]
    assert found.why == {"empty.jpg": "empty file (0 bytes)",
                         "folder.jpg": "a folder, not an image file (sub-folders are not searched)",
                         "gone.jpg": f"broken symbolic link (to {tmp_path / 'nowhere.jpg'})",
                         "locked.jpg": "cannot be read (permission denied)",
                         "notes.txt": "not an image ending (.txt)",
                         "pipe.png": "not a regular file (a device, pipe or socket)"}
    with pytest.raises(InputError, match=r"no images \(.*empty.jpg: empty file"):
        for p in found.images:
            p.unlink()
        list_images(tmp_path)


# -- duplicates ----------------------------------------------------------------------------------

def _print(gray: np.ndarray, digest: str) -> Fingerprint:
    from sfm.duplicates import _shrink

    return Fingerprint(digest, gray.shape, _shrink(gray, 256))


@pytest.mark.parametrize("shift, duplicate", [(0.0, True), (0.25, True), (2.0, False), (5.0, False)])
def test_near_identical_frames(shift, duplicate):
    """A frame moved by ``shift`` pixels, with noise and another exposure: near-identical up to
    about a pixel of image motion (``max_motion_px`` 1)."""
    rng = np.random.default_rng(3)
    gray = cv2.cvtColor(cv2.imread(str(FOUNTAIN_SAMPLE / "images" / "0004.jpg")), cv2.COLOR_BGR2GRAY) / 255.0
    h, w = gray.shape
    moved = cv2.warpAffine(gray, np.array([[1.0, 0, shift], [0, 1.0, 0.3 * shift]]), (w, h),
                           flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    moved = 1.1 * moved + 0.02 + rng.normal(0.0, 2.0 / 255, moved.shape)
    found = find_duplicates(["a", "b"], [_print(gray, "1"), _print(moved, "2")])
    assert (1 in found) == duplicate
    if duplicate:
        assert found[1]["of"] == "a" and found[1]["why"] == "near-identical" and 0 <= found[1]["motion_px"] <= 1.0


def test_consecutive_frames_of_a_sequence_are_not_duplicates():
    names = sorted(p.name for p in (FOUNTAIN_SAMPLE / "images").iterdir())
    grays = [cv2.imread(str(FOUNTAIN_SAMPLE / "images" / n), cv2.IMREAD_GRAYSCALE) / 255.0 for n in names]
    assert find_duplicates(names, [_print(g, n) for g, n in zip(grays, names)]) == {}
    # the same bytes under two names are, whatever the pixels
    found = find_duplicates(["x", "y", "z"], [_print(grays[0], "d"), _print(grays[1], "e"), _print(grays[2], "d")])
    assert found == {2: {"of": "x", "why": "identical bytes"}}
    assert find_duplicates(["x", "y"], [_print(grays[0], "d"), _print(grays[0], "d")],
                           DuplicateOptions(enabled=False)) == {}
    # no texture: no motion can be measured, never a duplicate
    flat = np.full((100, 150), 0.5)
    assert image_motion(flat, flat) == (float("inf"), float("inf"))
    with pytest.raises(ValueError, match="max_motion_px"):
        DuplicateOptions(max_motion_px=-1)


# -- cameras -------------------------------------------------------------------------------------

def test_several_known_cameras_by_size_and_by_list(tmp_path):
    a = Camera.pinhole(500, 500, 319.5, 239.5, 640, 480, camera_id=1)
    b = Camera.pinhole(900, 900, 511.5, 383.5, 1024, 768, camera_id=2)
    c = Camera.pinhole(510, 510, 319.5, 239.5, 640, 480, camera_id=3)
    src = tmp_path / "cameras.txt"
    images = [(tmp_path / "x.jpg", 640, 480), (tmp_path / "y z.jpg", 1024, 768)]
    assert [k.camera_id for k in assign_known_cameras(images, {1: a, 2: b}, src)] == [1, 2]
    with pytest.raises(InputError, match=r"cameras 1, 3 all fit x.jpg \(640x480\).*--camera-list"):
        assign_known_cameras(images, {1: a, 2: b, 3: c}, src)
    with pytest.raises(InputError, match="no camera is for 1024x768 images like y z.jpg"):
        assign_known_cameras(images, {1: a, 3: c}, src, {"x.jpg": 3})
    listing = tmp_path / "list.txt"
    listing.write_text("# image camera\nx.jpg 3\ny z.jpg 2\n")
    chosen = read_camera_list(listing, {1: a, 2: b, 3: c})
    assert chosen == {"x.jpg": 3, "y z.jpg": 2}
    assert [k.camera_id for k in assign_known_cameras(images, {1: a, 2: b, 3: c}, src, chosen, listing)] == [3, 2]
    with pytest.raises(InputError, match=r"list.txt: camera 1 is for 640x480 images, but y z.jpg is 1024x768"):
        assign_known_cameras(images, {1: a, 2: b}, src, {"y z.jpg": 1}, listing)
    for text, message in [("x.jpg\n", "list.txt:1: expected 'IMAGE_NAME CAMERA_ID'"),
                          ("x.jpg one\n", "list.txt:1: camera id 'one' is not a whole number"),
                          ("x.jpg 1\nx.jpg 9\n", "list.txt:2: camera id 9 is not in the cameras file"),
                          ("x.jpg 1\n\nx.jpg 3\n", "list.txt:3: x.jpg is given cameras 1 and 3"),
                          ("# nothing\n", "no 'IMAGE_NAME CAMERA_ID' line")]:
        listing.write_text(text)
        with pytest.raises(InputError, match=message):
            read_camera_list(listing, {1: a, 2: b, 3: c})


def test_ambiguous_cameras_on_the_command_line(tmp_path, capsys):
    folder = tmp_path / "images"
    folder.mkdir()
    for n in ("0002.jpg", "0003.jpg"):
        cv2.imwrite(str(folder / n), _half(n))
    cams = tmp_path / "cameras.txt"
    write_cameras_txt(cams, {1: _half_camera(1), 4: _half_camera(4)})
    code, err = _run(capsys, folder, "-o", tmp_path / "out", "--camera", cams)
    assert code == 2 and "cameras 1, 4 all fit 0002.jpg (512x342)" in err and "--camera-list" in err
    listing = tmp_path / "list.txt"
    listing.write_text("0002.jpg 4\n")
    code, err = _run(capsys, folder, "-o", tmp_path / "out", "--camera-list", listing)
    assert code == 2 and "list.txt: a camera list needs the cameras file" in err
    listing.write_text("0002.jpg 7\n")
    code, err = _run(capsys, folder, "-o", tmp_path / "out", "--camera", cams, "--camera-list", listing)
    assert code == 2 and "list.txt:1: camera id 7 is not in the cameras file" in err
    listing.write_text("0002.jpg 4\n")
    code, err = _run(capsys, folder, "-o", tmp_path / "out", "--camera", cams, "--camera-list", listing)
    assert code == 2 and "0003.jpg" in err and "list.txt does not name it" in err


# -- the output folder ---------------------------------------------------------------------------

def test_one_run_at_a_time_and_leftovers_removed(tmp_path):
    lock = FolderLock.acquire(tmp_path / ".sfm-lock", "output folder")
    # the lock is per process: another process cannot take it while we hold it
    import subprocess
    import sys

    probe = ("import sys; from sfm.run_folder import FolderLock; from sfm.inputs import InputError\n"
             "try:\n FolderLock.acquire(sys.argv[1], 'output folder')\nexcept InputError as e:\n print(e)\n")
    text = subprocess.run([sys.executable, "-c", probe, str(tmp_path / ".sfm-lock")], capture_output=True,
                          text=True, check=True).stdout
    assert f"another sfm run (process {os.getpid()}) is using this output folder" in text
    lock.release()
    assert not (tmp_path / ".sfm-lock").exists()
    text = subprocess.run([sys.executable, "-c", probe, str(tmp_path / ".sfm-lock")], capture_output=True,
                          text=True, check=True).stdout
    assert text == ""
    # a scratch folder whose lock no living process holds is a leftover; one held is not
    (tmp_path / ".sfm-scratch-dead").mkdir()
    (tmp_path / ".sfm-scratch-dead" / ".sfm-lock").write_text("12345\n")
    (tmp_path / ".sfm-scratch-dead" / "00000.gray.npy").write_bytes(b"x" * 100)
    (tmp_path / ".sfm-scratch-live").mkdir()
    live = FolderLock.acquire(tmp_path / ".sfm-scratch-live" / ".sfm-lock", "scratch folder")
    child = subprocess.run([sys.executable, "-c", "import sys; from sfm.run_folder import remove_stale_scratch; "
                            "print(remove_stale_scratch(sys.argv[1]))", str(tmp_path)],
                           capture_output=True, text=True, check=True).stdout
    assert child.strip() == "['.sfm-scratch-dead']"
    assert (tmp_path / ".sfm-scratch-live").is_dir() and not (tmp_path / ".sfm-scratch-dead").exists()
    live.release()  # and its lock file removed: a folder without one is a leftover once it is old
    assert remove_stale_scratch(tmp_path) == []
    os.utime(tmp_path / ".sfm-scratch-live", (1e9, 1e9))
    assert remove_stale_scratch(tmp_path) == [".sfm-scratch-live"]
    # temporaries of atomic writes and of the staging; a log of a living run stays
    for name in (".points.tmp-abc.ply", ".report.tmp-x.json", f".reconstruct.log.tmp-{os.getpid()}",
                 ".reconstruct.log.tmp-999999999"):
        (tmp_path / name).write_text("x")
    (tmp_path / ".sparse.abc.tmp").mkdir()
    (tmp_path / ".sfm-out-xyz").mkdir()
    removed = remove_stale_temporaries(tmp_path)
    assert sorted(removed) == sorted([".points.tmp-abc.ply", ".report.tmp-x.json", ".reconstruct.log.tmp-999999999",
                                      ".sparse.abc.tmp", ".sfm-out-xyz"])
    assert (tmp_path / f".reconstruct.log.tmp-{os.getpid()}").exists()


def test_outputs_replace_an_earlier_set(tmp_path):
    out, staging = tmp_path / "out", tmp_path / "out" / ".sfm-out-1"
    for k in range(4):
        (out / "sparse" / str(k)).mkdir(parents=True)
    (out / "points.ply").write_text("old")
    (out / "report.json").write_text("old")
    (out / "reconstruct.log").write_text("log")
    (staging / "sparse" / "0").mkdir(parents=True)
    (staging / "report.json").write_text("new")
    publish(staging, out)
    assert sorted(p.name for p in out.iterdir()) == ["reconstruct.log", "report.json", "sparse"]
    assert [p.name for p in (out / "sparse").iterdir()] == ["0"] and (out / "report.json").read_text() == "new"


# -- the whole engine on a folder with everything in it ----------------------------------------

@pytest.fixture(scope="module")
def odd_folder(tmp_path_factory):
    """The half-size sample under names in natural order with spaces and umlauts, a copy, a frame of
    a camera standing still, a damaged JPEG, and files that are no images; run with two known
    cameras (one of another size) into a folder that holds an earlier run and a killed run's scratch."""
    tmp = tmp_path_factory.mktemp("odd")
    folder = tmp / "Bilder mit Ümlaut"
    folder.mkdir()
    rng = np.random.default_rng(7)
    names = {"0002.jpg": "bild 9 ä.jpg", "0003.jpg": "bild 10.jpg", "0004.jpg": "bild 11.jpg",
             "0005.jpg": "bild 12.jpg", "0006.jpg": "bild 100.jpg"}
    for src, dst in names.items():
        ok, data = cv2.imencode(".jpg", _half(src), [cv2.IMWRITE_JPEG_QUALITY, 95])
        data = data.tobytes()
        (folder / dst).write_bytes(_damage_jpeg(data, rng) if dst == "bild 11.jpg" else data)
    shutil.copy(folder / "bild 10.jpg", folder / "copy of bild 10.jpg")
    still = cv2.imread(str(folder / "bild 12.jpg")).astype(np.float64)
    still = np.clip(still + rng.normal(0.0, 1.5, still.shape), 0, 255).astype(np.uint8)
    cv2.imwrite(str(folder / "bild 12b.jpg"), still, [cv2.IMWRITE_JPEG_QUALITY, 90])
    (folder / "empty.jpg").write_bytes(b"")
    (folder / "folder.jpg").mkdir()
    (folder / "gone.jpg").symlink_to(folder / "nowhere.jpg")
    (folder / "text.jpg").write_text("not a JPEG")
    (folder / "notes.txt").write_text("x")
    cams = tmp / "cameras.txt"
    write_cameras_txt(cams, {1: _half_camera(1), 2: Camera.pinhole(700, 700, 399.5, 299.5, 800, 600, camera_id=2)})
    locked = folder / "locked.jpg"
    shutil.copy(folder / "bild 9 ä.jpg", locked)
    locked.chmod(0)
    out = tmp / "out ü"
    for k in range(4):
        (out / "sparse" / str(k)).mkdir(parents=True)
    (out / "points.ply").write_text("an earlier run's points")
    (out / ".sfm-scratch-killed").mkdir()
    (out / ".sfm-scratch-killed" / ".sfm-lock").write_text("999999\n")
    with pytest.MonkeyPatch.context() as mp:
        if os.geteuid() == 0:  # root reads anything: let the permission check see what a user would
            real = os.access
            mp.setattr(os, "access", lambda p, mode, **kw: False if str(p) == str(locked) else real(p, mode, **kw))
        code = main(["reconstruct", str(folder), "-o", str(out), "--camera", str(cams), "--order", "name", "-q"])
    return code, out, json.loads((out / "report.json").read_text())


def test_odd_folder_orients_and_reports_everything(odd_folder):
    code, out, report = odd_folder
    assert code == 0
    assert report["skipped_files"] == {
        "empty.jpg": "empty file (0 bytes)", "folder.jpg": "a folder, not an image file (sub-folders are not searched)",
        "gone.jpg": f"broken symbolic link (to {out.parent / 'Bilder mit Ümlaut' / 'nowhere.jpg'})",
        "locked.jpg": "cannot be read (permission denied)", "notes.txt": "not an image ending (.txt)"}
    assert list(report["unreadable"]) == ["text.jpg"] and "text.jpg" in report["unreadable"]["text.jpg"]
    assert report["duplicates"]["copy of bild 10.jpg"] == {"of": "bild 10.jpg", "why": "identical bytes"}
    still = report["duplicates"]["bild 12b.jpg"]
    assert still["of"] == "bild 12.jpg" and still["why"] == "near-identical" and still["motion_px"] < 1.0
    assert list(report["damaged"]) == ["bild 11.jpg"] and report["damaged"]["bild 11.jpg"]["why"]
    # in natural order; the damaged image in it if it orients with the others, else listed as left out
    order = report["stages"]["order"]["order"]
    assert order == ["bild 9 ä.jpg", "bild 10.jpg", "bild 11.jpg", "bild 12.jpg", "bild 100.jpg"]
    models = report["stages"]["final_adjustment"]["models"]
    assert len(models) == 1
    others = ["bild 9 ä.jpg", "bild 10.jpg", "bild 12.jpg", "bild 100.jpg"]
    if report["damaged"]["bild 11.jpg"]["kept"]:
        assert models[0]["images"] == order and report["not_oriented"] == {}
    else:
        assert models[0]["images"] == others and "damaged" in report["not_oriented"]["bild 11.jpg"]
    assert report["intrinsics"]["per_image"] == {n: 1 for n in order}  # the camera of their size
    # the earlier run's model parts and the killed run's scratch are gone; the new set is whole
    assert sorted(p.name for p in out.iterdir()) == ["points.ply", "reconstruct.log", "report.json", "sparse"]
    assert [p.name for p in (out / "sparse").iterdir()] == ["0"]
    assert report["removed_leftovers"] == [".sfm-scratch-killed"]
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    names = {"bild 9 ä.jpg": "0002.jpg", "bild 10.jpg": "0003.jpg", "bild 11.jpg": "0004.jpg",
             "bild 12.jpg": "0005.jpg", "bild 100.jpg": "0006.jpg"}
    for image in rec.images.values():
        image.name = names[image.name]
    res = evaluate_reconstruction(rec, GT)
    assert res["registered"] == len(models[0]["images"]) and 1e-5 < res["pos_err_median"] < 0.05
    log = (out / "reconstruct.log").read_text(encoding="utf-8")
    for name in ("gone.jpg", "empty.jpg", "locked.jpg", "text.jpg", "bild 11.jpg", "copy of bild 10.jpg", "bild 12b.jpg"):
        assert name in log


def test_a_run_that_makes_no_model_leaves_no_old_points(odd_folder, tmp_path, capsys):
    _, out, _ = odd_folder
    rng = np.random.default_rng(1)
    noise = tmp_path / "noise"
    noise.mkdir()
    for k in range(2):
        cv2.imwrite(str(noise / f"n{k}.png"), rng.integers(0, 256, (342, 512, 3), dtype=np.uint8))
    target = tmp_path / "out"
    shutil.copytree(out, target)
    code, err = _run(capsys, noise, "-o", target)
    assert code == 1
    assert sorted(p.name for p in target.iterdir()) == ["reconstruct.log", "report.json", "sparse"]
    assert list((target / "sparse").iterdir()) == []
    report = json.loads((target / "report.json").read_text())
    assert set(report["not_oriented"]) == {"n0.png", "n1.png"}


def test_mixed_image_sizes_without_known_intrinsics(tmp_path, capsys):
    """Three images at 512 and three at 640 pixels wide, no --camera: one camera per size, each
    focal length refined to the true one (the sample's scaled) within 2 %, one model of six."""
    folder = tmp_path / "images"
    folder.mkdir()
    for k, name in enumerate(["0002.jpg", "0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg", "0007.jpg"]):
        size = HALF if k < 3 else (640, 427)
        image = cv2.imread(str(FOUNTAIN_SAMPLE / "images" / name))
        cv2.imwrite(str(folder / name), cv2.resize(image, size, interpolation=cv2.INTER_AREA))
    code, _ = _run(capsys, folder, "-o", tmp_path / "out", "--order", "name")
    assert code == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["intrinsics"]["cameras"] == 2 and report["not_oriented"] == {}
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    true_f = read_cameras_txt(FOUNTAIN_SAMPLE / "cameras.txt")[1].params[0] / 1024
    assert sorted((c.width, c.height) for c in rec.cameras.values()) == [HALF, (640, 427)]
    for cam in rec.cameras.values():
        assert cam.params[0] == pytest.approx(true_f * cam.width, rel=0.02)
    res = evaluate_reconstruction(rec, GT)
    assert res["registered"] == 6 and 1e-5 < res["pos_err_median"] < 0.05


def test_resources_and_other_runs_on_the_command_line(tmp_path, capsys, monkeypatch):
    """Through the CLI: an image too small for the pyramid, a missing image folder, another run
    holding the output folder, too little memory, a full scratch disk: exit 2, a message naming
    the file or folder, nothing left behind."""
    import errno
    import subprocess
    import sys

    from sfm import feature_store, memory

    folder = tmp_path / "images"
    folder.mkdir()
    for n in ("0002.jpg", "0003.jpg"):
        cv2.imwrite(str(folder / n), _half(n))
    cv2.imwrite(str(folder / "tiny.png"), np.zeros((40, 60), np.uint8))
    cams = tmp_path / "cameras.txt"
    write_cameras_txt(cams, {1: _half_camera(1)})
    shutil.copy(folder / "0002.jpg", tmp_path / "single.jpg")
    (folder / "0003.jpg").rename(tmp_path / "0003.jpg")
    code, err = _run(capsys, folder, "-o", tmp_path / "o1", "--camera", cams)
    assert code == 2 and "tiny.png: too small to use (image of 60 x 40 px is smaller than the top pyramid" in err
    (tmp_path / "0003.jpg").rename(folder / "0003.jpg")
    code, err = _run(capsys, tmp_path / "nothing", "-o", tmp_path / "o2")
    assert code == 2 and "nothing: no such folder" in err and not (tmp_path / "o2").exists()
    # another process holds the output folder
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from sfm.run_folder import FolderLock; "
                               "FolderLock.acquire(sys.argv[1], 'output folder'); print('held', flush=True); "
                               "time.sleep(120)", str(tmp_path / "o3" / ".sfm-lock")], stdout=subprocess.PIPE, text=True)
    try:
        (tmp_path / "o3").mkdir()
        assert holder.stdout.readline().strip() == "held"
        code, err = _run(capsys, folder, "-o", tmp_path / "o3", "--camera", cams)
        assert code == 2 and f"o3: another sfm run (process {holder.pid}) is using this output folder" in err
    finally:
        holder.kill()
        holder.wait()
    # too little memory for even one worker: stops before any work, naming the largest image
    monkeypatch.setattr(memory, "available_memory", lambda: 1 << 20)
    code, err = _run(capsys, folder, "-o", tmp_path / "o4", "--camera", cams)
    assert code == 2 and "0002.jpg" in err and "memory" in err
    monkeypatch.undo()
    # a full scratch disk: the message names the folder the scratch was made in
    def full(path, array):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(feature_store, "_save", full)
    code, err = _run(capsys, folder, "-o", tmp_path / "o5", "--camera", cams, "--scratch", tmp_path / "fast disk")
    assert code == 2 and f"{tmp_path / 'fast disk'}: cannot write the scratch files" in err and "No space left" in err
    assert list((tmp_path / "fast disk").iterdir()) == []
    for out in ("o1", "o4", "o5"):
        assert sorted(p.name for p in (tmp_path / out).iterdir()) == ["reconstruct.log"]
