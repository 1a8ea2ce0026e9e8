"""The whole engine on the bundled sample, and its handling of bad input."""

import json
import shutil

import numpy as np
import pycolmap
import pytest

from datasets import FOUNTAIN_SAMPLE
from sfm.cli import main
from sfm.evaluation import evaluate_reconstruction, poses_of

CAMERA = FOUNTAIN_SAMPLE / "cameras.txt"
GT = pycolmap.Reconstruction(str(FOUNTAIN_SAMPLE / "gt"))


def _images(tmp_path, names):
    folder = tmp_path / "images"
    folder.mkdir()
    for n in names:
        shutil.copy(FOUNTAIN_SAMPLE / "images" / n, folder / n)
    return folder


@pytest.fixture(scope="module")
def four_image_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    images = _images(tmp, ["0002.jpg", "0003.jpg", "0004.jpg", "0005.jpg"])
    assert main(["reconstruct", str(images), "-o", str(tmp / "out"), "--camera", str(CAMERA), "-q"]) == 0
    return tmp / "out"


def test_sample_is_reconstructed_accurately(four_image_run):
    out = four_image_run
    assert {"sparse", "points.ply", "report.json", "reconstruct.log"} <= {p.name for p in out.iterdir()}
    assert not [p for p in out.rglob(".*tmp*")]
    assert not [p for p in out.iterdir() if p.name.startswith(".sfm-scratch")]  # removed at the end
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    res = evaluate_reconstruction(rec, GT)
    assert res["registered"] == 4 and res["points3D"] > 300
    # metres: the sample is 1024 px wide, the scene about 10 m deep
    assert 1e-5 < res["pos_err_median"] < 0.02
    assert 1e-4 < res["rot_err_median_deg"] < 0.2
    assert 0.005 < res["mean_reproj_px"] < 0.3
    report = json.loads((out / "report.json").read_text())
    model = report["stages"]["final_adjustment"]["models"][0]
    assert 0.01 < model["sigma0"] < 1.0 and report["not_oriented"] == {}
    assert set(report["stages"]) >= {"load", "features", "pairs", "orientation", "densify", "final_adjustment",
                                     "outputs"}
    pair_seconds = [p["seconds"] for p in report["stages"]["pairs"]["pairs"].values()]
    assert len(pair_seconds) == 5 and 0.0 < min(pair_seconds)  # 3 pairs (i, i + 1), 2 pairs (i, i + 2)
    assert sum(pair_seconds) < 3.0 * report["stages"]["pairs"]["seconds"]  # per pair, not cumulative
    # points seen in two images are kept as well: the triplets keep their pairs' two-view points
    # (TripletOptions.two_view_points="all"), the densification those of the pairs (i, i + 2)
    dense = report["stages"]["densify"]["models"][0]
    assert int(dense["points_by_track_length"]["2"]) > 0.3 * dense["points"]
    assert dense["points"] > dense["points_before"] and res["points3D"] > 0.8 * dense["points"]


def test_same_seed_same_model_for_any_workers(tmp_path):
    images = _images(tmp_path, ["0003.jpg", "0004.jpg", "0005.jpg"])
    poses = []
    scratch = tmp_path / "scratch"  # the second run keeps its images and features there meanwhile
    for workers, extra in (("1", []), ("2", ["--scratch", str(scratch)])):
        out = tmp_path / f"out{workers}"
        assert main(["reconstruct", str(images), "-o", str(out), "--camera", str(CAMERA), "--workers", workers,
                     "--seed", "3", "-q", *extra]) == 0
        poses.append(poses_of(pycolmap.Reconstruction(str(out / "sparse" / "0"))))
    assert scratch.is_dir() and not list(scratch.iterdir())  # its scratch folder is gone again
    assert json.loads((tmp_path / "out2" / "report.json").read_text())["scratch_dir"] == str(scratch)
    assert poses[0].keys() == poses[1].keys()
    for k in poses[0]:
        assert np.array_equal(poses[0][k].rotation, poses[1][k].rotation)
        assert np.array_equal(poses[0][k].translation, poses[1][k].translation)


def test_an_executor_passed_in_gives_the_same_model(tmp_path):
    """Through an executor of our caller's (threads here: nothing inherited, the images go with the
    tasks) the model is that of the serial run."""
    from concurrent.futures import ThreadPoolExecutor

    from sfm.reconstruct import ReconstructOptions, reconstruct

    images = _images(tmp_path, ["0003.jpg", "0004.jpg", "0005.jpg"])
    options = ReconstructOptions(seed=3, progress=False)
    serial = reconstruct(images, tmp_path / "serial", CAMERA, options)
    with ThreadPoolExecutor(2) as pool:
        threaded = reconstruct(images, tmp_path / "threaded", CAMERA, options, executor=pool)
    assert len(serial.models) == len(threaded.models) == 1
    a, b = serial.models[0], threaded.models[0]
    assert np.array_equal(a.images, b.images) and a.n_points == b.n_points
    assert all(np.array_equal(p.matrix, q.matrix) for p, q in zip(a.poses, b.poses))


def test_features_come_back_without_level_0_and_are_whole_again():
    """A features task returns the pyramid without level 0; attached to its image it equals the
    features computed in place, and level 0 is the image's grey array itself (held once)."""
    from matching.image_io import load_image
    from matching.pairs import FeatureOptions, prepare_image
    from sfm.reconstruct import _attach, _features_task

    image = load_image(FOUNTAIN_SAMPLE / "images" / "0003.jpg")
    detached = _features_task((image, FeatureOptions()))
    assert len(detached[0]) == len(prepare_image(image).pyramid) - 1
    attached, direct = _attach(image, detached), prepare_image(image)
    assert attached.pyramid[0] is image.gray and not attached.pyramid[0].flags.writeable
    assert len(attached.pyramid) == len(direct.pyramid) and attached.pyramid.sigma == direct.pyramid.sigma
    for a, b, pa, pb in zip(attached.pyramid, direct.pyramid, attached.points, direct.points):
        assert np.array_equal(a, b) and np.array_equal(pa.xy, pb.xy) and np.array_equal(pa.cov, pb.cov)


def _run(capsys, *args):
    code = main(["reconstruct", *map(str, args), "-q"])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.err


def test_bad_input_gives_a_message_and_no_output(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, err = _run(capsys, empty, "-o", tmp_path / "o1")
    assert code == 2 and "empty" in err and "no images" in err
    text = tmp_path / "text"
    text.mkdir()
    (text / "a.txt").write_text("x")
    code, err = _run(capsys, text, "-o", tmp_path / "o2")
    assert code == 2 and "none with an image ending" in err
    (tmp_path / "s").mkdir()
    single = _images(tmp_path / "s", ["0002.jpg"])
    code, err = _run(capsys, single, "-o", tmp_path / "o3", "--camera", CAMERA)
    assert code == 2 and "at least 2" in err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.jpg").write_bytes(b"\xff\xd8\xff\xe0garbage")
    (broken / "b.jpg").write_bytes(b"")
    code, err = _run(capsys, broken, "-o", tmp_path / "o4")
    assert code == 2 and "a.jpg" in err and "b.jpg" in err
    for out in ("o1", "o2", "o3", "o4"):
        leftovers = [p.name for p in (tmp_path / out).iterdir()] if (tmp_path / out).exists() else []
        assert set(leftovers) <= {"reconstruct.log"}


def test_camera_file_that_does_not_fit(tmp_path, capsys):
    images = _images(tmp_path, ["0002.jpg", "0003.jpg"])
    cams = tmp_path / "cameras.txt"
    cams.write_text("1 PINHOLE 640 480 500 500 320 240\n")
    code, err = _run(capsys, images, "-o", tmp_path / "out", "--camera", cams)
    assert code == 2 and "cameras.txt" in err and "640x480" in err and "1024x683" in err
    bad = tmp_path / "bad.txt"
    bad.write_text("1 PINHOLE 640 480 500\n")
    code, err = _run(capsys, images, "-o", tmp_path / "out", "--camera", bad)
    assert code == 2 and "bad.txt:1" in err
    (tmp_path / "file").write_text("x")
    code, err = _run(capsys, images, "-o", tmp_path / "file" / "out", "--camera", CAMERA)
    assert code == 2 and "output folder" in err
    code, err = _run(capsys, images, "-o", tmp_path / "out2", "--camera", CAMERA, "--scratch", tmp_path / "file" / "s")
    assert code == 2 and "scratch folder" in err and "file" in err
    # the misfit is found once the images are decoded, into the scratch folder: that is removed again
    for out in ("out", "out2"):
        assert not [p for p in (tmp_path / out).iterdir() if p.name != "reconstruct.log"]


def test_an_image_that_cannot_be_oriented_splits_the_sequence_and_is_listed(tmp_path):
    """Six sample images at half size with a noise image in the middle, in name order: the sequence
    splits there, the largest model grows by resection of the other part's images (one model of
    six), the noise image is listed with the reasons."""
    import cv2

    from sfm.geometry.camera import Camera, read_cameras_txt, write_cameras_txt

    folder = tmp_path / "images"
    folder.mkdir()
    names = ["0002.jpg", "0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg", "0007.jpg"]
    for n in names:
        image = cv2.imread(str(FOUNTAIN_SAMPLE / "images" / n))
        cv2.imwrite(str(folder / n), cv2.resize(image, (512, 342), interpolation=cv2.INTER_AREA))
    rng = np.random.default_rng(0)
    cv2.imwrite(str(folder / "0004_noise.jpg"), rng.integers(0, 256, (342, 512, 3), dtype=np.uint8))
    half = read_cameras_txt(CAMERA)[1].scaled(0.5)
    write_cameras_txt(tmp_path / "cameras.txt", {1: Camera(half.model, 512, 342, half.params, 1)})
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "-o", str(out), "--camera", str(tmp_path / "cameras.txt"), "-q",
                 "--order", "name"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["stages"]["order"]["chosen"] == "name" and report["stages"]["order"]["why"] == "requested"
    # the sequence splits at the noise image into 0002-0004 and 0005-0007 ...
    sequence = report["stages"]["orientation"]
    failed = [m for m in sequence["models"] if not m["success"]]
    assert len(failed) == 3 and all(m["reason"] for m in failed)  # the triplets that contain it, with the reason
    # ... and the three images of the second part join the first by resection
    grow = report["stages"]["grow"]
    assert sorted(grow["added"]) == ["0005.jpg", "0006.jpg", "0007.jpg"]
    for name in grow["added"]:
        resection = grow["images"][name]["resection"]
        assert resection["inliers"] >= 20 and 0.0 < resection["rms_px"] < 1.5
    models = report["stages"]["final_adjustment"]["models"]
    assert [sorted(m["images"]) for m in models] == [names]
    assert sorted(p.name for p in (out / "sparse").iterdir()) == ["0"]
    why = report["not_oriented"]["0004_noise.jpg"]
    assert "pair 0004.jpg|0004_noise.jpg" in why and "triplet" in why and "grow:" in why
    res = evaluate_reconstruction(pycolmap.Reconstruction(str(out / "sparse" / "0")), GT)
    assert res["registered"] == 6 and res["points3D"] > 300
    assert 1e-5 < res["pos_err_median"] < 0.05

    # ordered by overlap, the noise image (which overlaps nothing) goes to an end: one model of six
    out = tmp_path / "out_auto"
    assert main(["reconstruct", str(folder), "-o", str(out), "--camera", str(tmp_path / "cameras.txt"), "-q"]) == 0
    report = json.loads((out / "report.json").read_text())
    order = report["stages"]["order"]
    assert order["chosen"] == "overlap" and order["order"] == names + ["0004_noise.jpg"]
    assert min(order["neighbour_scores"][:-1]) > 20 and order["neighbour_scores"][-1] == 0
    assert 1.5 < order["cost"]["name"] / order["cost"]["overlap"] < 2.5 and order["seconds"] > 0  # recorded; no bound
    models = report["stages"]["final_adjustment"]["models"]
    assert [m["images"] for m in models] == [names] and list(report["not_oriented"]) == ["0004_noise.jpg"]
    res = evaluate_reconstruction(pycolmap.Reconstruction(str(out / "sparse" / "0")), GT)
    assert res["registered"] == 6 and 1e-5 < res["pos_err_median"] < 0.05


def _blas_threads() -> list[int]:
    from threadpoolctl import threadpool_info

    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_our_worker_processes_run_blas_on_one_thread():
    """The engine's pools hold BLAS at one thread per worker (the workers fill the cores); the
    limit reconstruct sets around its own work restores the threads afterwards."""
    from sfm.orientation.block import blas_limit
    from sfm.reconstruct import _own_pool

    with _own_pool(2)[0] as pool:
        counts = [pool.submit(_blas_threads).result() for _ in range(4)]
    assert counts and all(c and set(c) == {1} for c in counts)
    before = _blas_threads()
    with blas_limit(1):
        assert set(_blas_threads()) == {1}
    assert _blas_threads() == before


def test_a_full_scratch_disk_is_a_clear_error(tmp_path, monkeypatch):
    """A scratch file that cannot be written (here: as on a full disk) ends the run with a message
    naming the folder and the cause; the scratch folder is removed, nothing is left in OUT_DIR."""
    import errno

    from sfm import feature_store
    from sfm.inputs import InputError
    from sfm.reconstruct import ReconstructOptions, reconstruct

    def full(path, array):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(feature_store, "_save", full)
    images = _images(tmp_path, ["0003.jpg", "0004.jpg"])
    with pytest.raises(InputError, match="scratch files.*No space left on device.*--scratch"):
        reconstruct(images, tmp_path / "out", CAMERA, ReconstructOptions(progress=False))
    assert not list((tmp_path / "out").iterdir())


def test_without_intrinsics_a_second_pass_starts_from_the_refined_ones(tmp_path):
    """No cameras.txt and no EXIF focal length: the guess, 1.2 x 1024 px, is a third too long (the
    truth is 920 px) and the first pass leaves an image out; the second starts from the focal length
    the first refined and orients all four images."""
    from sfm.orientation.grow import GrowOptions
    from sfm.reconstruct import ReconstructOptions, reconstruct

    images = _images(tmp_path, ["0002.jpg", "0003.jpg", "0004.jpg", "0005.jpg"])
    # by default the image left out is resected into the model, with the wrong focal length refined
    # in the final adjustment: no second pass is needed
    out = tmp_path / "grown"
    assert main(["reconstruct", str(images), "-o", str(out), "-q"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert "second_pass" not in report and report["not_oriented"] == {} and len(report["stages"]["grow"]["added"]) == 1
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    res = evaluate_reconstruction(rec, GT)
    assert res["registered"] == 4 and 1e-4 < res["pos_err_median"] < 0.05
    assert 890.0 < rec.cameras[1].params[0] < 950.0
    # without the growing, the second pass
    out = tmp_path / "out"
    reconstruct(images, out, options=ReconstructOptions(grow=GrowOptions(enabled=False), progress=False))
    report = json.loads((out / "report.json").read_text())
    second = report["second_pass"]
    assert second["kept"] == "second" and second["second"]["not_oriented"] == []
    assert second["first"]["not_oriented"] or len(second["first"]["models"]) > 1
    assert second["cameras"]["1"]["initial_focal"] == pytest.approx(1228.8)
    assert 890.0 < second["cameras"]["1"]["refined_focal"] < 950.0
    assert set(second["stages_not_kept"]) == {"pairs", "orientation", "densify", "final_adjustment"}
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    res = evaluate_reconstruction(rec, GT)
    assert res["registered"] == 4 and 1e-4 < res["pos_err_median"] < 0.05
    assert 890.0 < rec.cameras[1].params[0] < 950.0
