"""``sfm compare``: numbers equal to sfm evaluate and pycolmap, the page in headless Chromium, bad input."""

import dataclasses
import html.parser
import json

import numpy as np
import pycolmap
import pytest

from sfm.bundle import problem_from_scene
from sfm.cli import main
from sfm.colmap_reference import ColmapOptions, colmap_reconstruct
from sfm.compare import CompareOptions, compare, read_models
from sfm.evaluation import Similarity
from sfm.geometry.camera import write_cameras_txt
from sfm.geometry.rigid import Rigid3, so3_exp
from sfm.outputs import to_colmap_model, write_report
from sfm.report.chromium import ChromiumError, find_chromium, load_page
from sfm.report.render import _SCRIPT, format_value, resolve
from sfm.synthetic import SceneOptions, make_scene

N_VIEWS = 8
NOISE = {"ours": 0.01, "colmap": 0.02}  # camera-centre noise, ground-truth units per axis


def _model(scene, names, sim: Similarity, noise: float, rng, keep=None):
    """The scene in a frame ``a`` with ``x_world = s R x_a + t``, centres and rotations perturbed, views ``keep``."""
    keep = list(range(scene.n_views)) if keep is None else list(keep)
    problem = problem_from_scene(scene)
    poses = []
    for v in keep:
        p = scene.cams_from_world[v]
        c = sim.rotation.T @ (p.center - sim.translation) / sim.scale + rng.normal(0, noise / sim.scale, 3)
        poses.append(Rigid3.from_center(so3_exp(rng.normal(0, 2e-4, 3)) @ p.rotation @ sim.rotation, c))
    remap = -np.ones(scene.n_views, np.int64)
    remap[keep] = np.arange(len(keep))
    sel = remap[problem.image_index] >= 0
    counts = np.bincount(problem.point_index[sel], minlength=problem.n_points)
    sel &= counts[problem.point_index] >= 2
    pts = np.flatnonzero(counts >= 2)
    pmap = -np.ones(problem.n_points, np.int64)
    pmap[pts] = np.arange(len(pts))
    world = (scene.points3D[pts] - sim.translation) @ sim.rotation / sim.scale
    sub = dataclasses.replace(problem, poses=tuple(poses), image_camera=np.zeros(len(keep), np.int64), points=world, image_index=remap[problem.image_index[sel]],
                              point_index=pmap[problem.point_index[sel]], pixels=problem.pixels[sel])
    return to_colmap_model(sub, [names[v] for v in keep])


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """Images folder, cameras.txt, ground truth, ours (an sfm reconstruct folder) and COLMAP (a run folder)."""
    root = tmp_path_factory.mktemp("compare")
    scene = make_scene(SceneOptions(n_cameras=N_VIEWS, n_points=150, noise_px=0.5, min_visible=2),
                       np.random.default_rng(11))
    names = [f"{v:04d}.png" for v in range(N_VIEWS)]
    images = root / "images"
    images.mkdir()
    for n in names:
        (images / n).write_bytes(b"x")  # only the names are used when both models are given
    write_cameras_txt(root / "cameras.txt", {1: scene.camera})
    gt = to_colmap_model(problem_from_scene(scene), names)
    gt.delete_all_points2D_and_points3D()
    (root / "gt").mkdir()
    gt.write_text(str(root / "gt"))
    rng = np.random.default_rng(12)
    ours = _model(scene, names, Similarity(0.3, so3_exp(np.array([0.3, -0.2, 1.0])), np.array([2.0, 0, 1])),
                  NOISE["ours"], rng)
    colmap = _model(scene, names, Similarity(2.5, so3_exp(np.array([-1.0, 0.4, 0.1])), np.array([0, -3.0, 0])),
                    NOISE["colmap"], rng, keep=[v for v in range(N_VIEWS) if v != 5])  # 0005 not registered
    (root / "ours" / "sparse" / "0").mkdir(parents=True)
    ours.write_binary(str(root / "ours" / "sparse" / "0"))
    per_image = {str(v): {"observations": 10, "pose_std": {"rotation_deg": [0.01, 0.02, 0.02], "translation": [1e-3] * 3},
                          "center_cov": (np.eye(3) * (NOISE["ours"] / 0.3) ** 2).tolist()} for v in range(N_VIEWS)}
    write_report(root / "ours" / "report.json", {
        "stages": {"load": {"seconds": 0.5}, "features": {"seconds": 2.0}, "pairs": {"seconds": 3.0},
                   "orientation": {"seconds": 1.0},
                   "final_adjustment": {"seconds": 0.5, "models": [
                       {"images": names, "sigma0": 0.98, "rms_px": 0.7, "gauge": "pose of image 0 fixed",
                        "per_image": per_image, "point_std_median": 0.004}]}},
        "seconds": 7.0})
    (root / "colmap" / "sparse" / "0").mkdir(parents=True)
    colmap.write_binary(str(root / "colmap" / "sparse" / "0"))
    write_report(root / "colmap" / "colmap_run.json", {"success": True, "message": "", "timings": {
        "feature_extraction": 1.5, "matching": 2.5, "mapping": 1.0, "total": 5.0},
        "options": {"matcher": "exhaustive", "max_num_features": 8192, "pycolmap": pycolmap.__version__}})
    out = root / "report"
    result = compare(images, out, root / "cameras.txt", root / "gt", root / "ours", root / "colmap",
                     CompareOptions(progress=False))
    return {"root": root, "out": out, "result": result, "names": names}


def test_report_files_and_summary(case):
    out, data = case["out"], case["result"].data
    assert case["result"].complete and data["missing"] == []
    assert {"report.html", "report.md", "comparison.json"} <= {p.name for p in out.iterdir()}
    assert json.loads((out / "comparison.json").read_text())["systems"]["ours"]["registered"] == N_VIEWS
    s = data["systems"]
    assert s["ours"]["registered"] == N_VIEWS and s["colmap"]["registered"] == N_VIEWS - 1
    assert "0005.png" not in s["colmap"]["per_image"] and "0005.png" in s["ours"]["per_image"]
    assert s["ours"]["timings"] == {"stages": {"load": 0.5, "features": 2.0, "pairs": 3.0, "orientation": 1.0,
                                              "final_adjustment": 0.5}, "total": 7.0}
    assert s["colmap"]["timings"]["total"] == 5.0 and s["ours"]["engine"]["sigma0"] == 0.98
    assert data["ellipses"]["available"] and [f["name"] for f in data["figures"]] == [
        "top_view", "image_errors", "residuals", "track_lengths"]
    assert data["summary"][0].startswith("ours registered more images")
    rec = pycolmap.Reconstruction(str(case["root"] / "ours" / "sparse" / "0"))
    assert s["ours"]["points3D"] == rec.num_points3D() and s["ours"]["observations"] == rec.compute_num_observations()
    assert s["ours"]["reprojection"]["mean_px"] == pytest.approx(rec.compute_mean_reprojection_error(), rel=1e-12)
    # 0.5 px noise per coordinate plus the perturbed poses: a residual of a few tenths of a pixel
    assert 0.2 < s["ours"]["reprojection"]["median_px"] < 3.0
    assert sum(s["ours"]["track_length"]["histogram"]["counts"]) == rec.num_points3D()
    assert sum(s["ours"]["reprojection"]["histogram"]["counts"]) == rec.compute_num_observations()


def test_numbers_equal_sfm_evaluate(case, capsys):
    data = case["result"].data
    for system in ("ours", "colmap"):
        assert main(["evaluate", str(case["root"] / system / "sparse" / "0"), str(case["root"] / "gt"), "--per-image"]) == 0
        printed = json.loads(capsys.readouterr().out)
        stored = json.loads((case["out"] / "comparison.json").read_text())["systems"][system]["vs_gt"]
        assert {k: printed[k] for k in stored} == stored == data["systems"][system]["vs_gt"]
        # the errors follow the injected centre noise (3 axes, a similarity fitted to 7 or 8 cameras)
        assert 0.3 * NOISE[system] < stored["pos_err_median"] < 3.0 * NOISE[system]
    ovc = data["ours_vs_colmap"]
    assert ovc["available"] and ovc["evaluation"]["common"] == N_VIEWS - 1
    assert ovc["to_gt_scale"] == pytest.approx(2.5, rel=0.02) and ovc["units"] == "ground-truth units"
    # differences between two noisy models: about the combined noise
    assert 0.3 * np.hypot(*NOISE.values()) < ovc["pos_diff_median"] < 3.0 * np.hypot(*NOISE.values())


def test_numbers_agree_with_pycolmap(case):
    gt = pycolmap.Reconstruction(str(case["root"] / "gt"))
    for system in ("ours", "colmap"):
        rec = pycolmap.Reconstruction(str(case["root"] / system / "sparse" / "0"))
        entry = case["result"].data["systems"][system]
        check = entry["vs_gt_check"]
        theirs = pycolmap.compare_reconstructions(rec, gt, alignment_error="proj_center",
                                                  max_proj_center_error=check["threshold"])
        errors = {e.image_name: e for e in theirs["errors"]}
        assert sorted(errors) == sorted(check["errors"]["per_image"]) == sorted(entry["vs_gt"]["per_image"])
        # our error formulas under pycolmap's alignment give pycolmap's errors
        fc = check["formula_check"]
        assert fc["max_abs_diff_pos"] < 1e-9 and fc["max_abs_diff_rot_deg"] < 1e-6
        for name, e in errors.items():
            assert check["errors"]["per_image"][name]["pos_err"] == pytest.approx(e.proj_center_error, rel=1e-6, abs=1e-12)
            # under the two alignments the errors differ by no more than the alignments do
            ours = entry["vs_gt"]["per_image"][name]
            assert abs(ours["pos_err"] - e.proj_center_error) <= fc["centre_max_diff"] + 1e-12
            assert abs(ours["rot_err_deg"] - e.rotation_error_deg) <= fc["rotation_diff_deg"] + 1e-9
        # and the alignments differ by what centres with this noise leave open: pycolmap takes the rotation
        # from the centres alone (0.01-0.02 units of noise over a few units: 0.5 to 2 deg), ours
        # from the cameras' rotations (0.01 deg of noise)
        assert check["scale_ratio"] == pytest.approx(1.0, abs=0.03) and 0.0 < fc["rotation_diff_deg"] < 3.0
        assert fc["centre_max_diff"] < 3 * NOISE[system]
        assert entry["vs_gt"]["rot_err_median_deg"] < 0.05 < check["errors"]["rot_err_median_deg"]
        assert check["errors"]["pos_err_median"] == pytest.approx(entry["vs_gt"]["pos_err_median"], rel=0.5)


def test_read_models_picks_the_largest(case, tmp_path):
    src = case["root"] / "ours" / "sparse" / "0"
    small = pycolmap.Reconstruction(str(src))
    for image_id in list(small.reg_image_ids())[3:]:
        small.deregister_frame(small.images[image_id].frame_id)
    for k, rec in (("0", small), ("1", pycolmap.Reconstruction(str(src)))):
        (tmp_path / "sparse" / k).mkdir(parents=True)
        rec.write_binary(str(tmp_path / "sparse" / k))
    models, error = read_models(tmp_path)
    assert error is None and [m.num_reg_images() for _, m in models] == [N_VIEWS, 3]
    assert models[0][0] == tmp_path / "sparse" / "1"
    (tmp_path / "notes").mkdir()
    assert "not a COLMAP model" in read_models(tmp_path / "notes")[1]
    assert "no such folder" in read_models(tmp_path / "missing")[1]


def test_model_folders_given_directly(case, tmp_path):
    """``--ours out/sparse/0`` still finds report.json; a bare COLMAP model has no timings or options."""
    import shutil

    root = case["root"]
    shutil.copytree(root / "colmap" / "sparse" / "0", tmp_path / "bare")
    result = compare(root / "images", tmp_path / "r", None, None, root / "ours" / "sparse" / "0", tmp_path / "bare",
                     CompareOptions(progress=False))
    data = result.data
    assert result.complete and not data["gt"]["available"] and data["ours_vs_colmap"]["units"] == "COLMAP model units"
    assert data["systems"]["ours"]["timings"]["total"] == 7.0 and data["systems"]["colmap"]["timings"] is None
    assert any("COLMAP: no timings" in n for n in data["notes"]) and data["systems"]["colmap"].get("options") is None
    # without a ground truth the differences are in COLMAP's units: 2.5 x smaller than in the world's
    assert data["ours_vs_colmap"]["pos_diff_median"] == pytest.approx(
        case["result"].data["ours_vs_colmap"]["pos_diff_median"] / case["result"].data["ours_vs_colmap"]["to_gt_scale"])
    assert [f["name"] for f in data["figures"]] == ["top_view", "image_errors", "residuals", "track_lengths"]


# ------------------------------------------------------------------------------------ bad input


def test_bad_models_are_reported_not_fatal(case, tmp_path, capsys):
    root = case["root"]
    (tmp_path / "not_a_model").mkdir()
    (tmp_path / "not_a_model" / "readme.txt").write_text("hello")
    out = tmp_path / "r1"
    code = main(["compare", str(root / "images"), "-o", str(out), "--camera", str(root / "cameras.txt"),
                 "--gt", str(root / "gt"), "--ours", str(tmp_path / "not_a_model"), "--colmap", str(root / "colmap")])
    assert code == 1
    printed = json.loads(capsys.readouterr().out)
    data = json.loads((out / "comparison.json").read_text())
    assert not data["complete"] and printed["missing"] == data["missing"]
    assert any("not_a_model: not a COLMAP model" in m for m in data["missing"])
    assert data["systems"]["colmap"]["vs_gt"]["registered"] == N_VIEWS - 1  # COLMAP is still compared
    page = (out / "report.html").read_text()
    assert "Missing from this report" in page and "not a COLMAP model" in page
    # a ground truth whose images have other names
    gt = pycolmap.Reconstruction(str(root / "gt"))
    for image in gt.images.values():
        image.name = "other_" + image.name
    (tmp_path / "gt_other").mkdir()
    gt.write_text(str(tmp_path / "gt_other"))
    result = compare(root / "images", tmp_path / "r2", None, tmp_path / "gt_other", root / "ours", root / "colmap",
                     CompareOptions(progress=False))
    missing = result.data["missing"]
    assert any("the ground truth has no image in common" in m for m in missing)
    assert any(m.startswith("ours against the ground truth") and "0 image(s) in common" in m for m in missing)
    assert result.data["ours_vs_colmap"]["available"]  # the two systems are still compared
    assert "no image in common" in (tmp_path / "r2" / "report.md").read_text()


def test_colmap_failing_and_our_run_failing(tmp_path, capsys):
    """Blank images: both systems run and make no model; the report says so (exit code 1)."""
    import cv2

    images = tmp_path / "blank"
    images.mkdir()
    for i in range(3):
        cv2.imwrite(str(images / f"{i:03d}.png"), np.full((64, 80), 120 + 4 * i, np.uint8))  # no duplicates
    assert main(["compare", str(images), "-o", str(tmp_path / "out"), "-q"]) == 1
    data = json.loads((tmp_path / "out" / "comparison.json").read_text())
    assert any(m.startswith("COLMAP: no model: incremental mapping returned no model") and "0 SIFT features" in m
               for m in data["missing"])
    assert any(m.startswith("ours: our reconstruction made no model") for m in data["missing"])
    assert data["systems"]["colmap"]["options"]["matcher"] == "exhaustive" and data["figures"] == []
    assert json.loads((tmp_path / "out" / "colmap" / "colmap_run.json").read_text())["success"] is False
    assert (tmp_path / "out" / "report.html").is_file()


def test_truly_bad_input_exits_2(case, tmp_path, capsys):
    assert main(["compare", str(tmp_path / "nothing"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "nothing: no such folder" in err and "Traceback" not in err and not (tmp_path / "out").exists()
    # a camera for other images than these, when a system has to run
    import cv2

    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.zeros((30, 40), np.uint8))
    assert main(["compare", str(tmp_path / "img"), "-o", str(tmp_path / "out"),
                 "--camera", str(case["root"] / "cameras.txt")]) == 2
    assert "is for 1024x768 images, but a.png is 40x30" in capsys.readouterr().err
    two = tmp_path / "two.txt"
    two.write_text("1 PINHOLE 40 30 50 50 20 15\n2 PINHOLE 40 30 60 60 20 15\n")
    assert main(["compare", str(tmp_path / "img"), "-o", str(tmp_path / "out"), "--camera", str(two)]) == 2
    assert "two.txt: 2 cameras; sfm compare takes one camera" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "img"), "-o", str(tmp_path / "out"), "--workers", "0"]) == 2
    assert "option workers: must be >= 1" in capsys.readouterr().err


def test_colmap_options_and_matcher_choice(tmp_path):
    with pytest.raises(ValueError, match="exhaustive_max_images"):
        ColmapOptions(exhaustive_max_images=1)
    with pytest.raises(ValueError, match="num_threads"):
        ColmapOptions(num_threads=0)
    import cv2

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((40, 40), 90, np.uint8))
    run = colmap_reconstruct(tmp_path, tmp_path / "run", None, ColmapOptions(exhaustive_max_images=2))
    assert not run.success and run.options["matcher"] == "sequential" and run.options["pairing"]["overlap"] == 10
    assert run.options["camera_mode"] == "AUTO" and set(run.timings) == {"feature_extraction", "matching", "mapping", "total"}


# ------------------------------------------------------------------------------------ the page in Chromium


class _Cells(html.parser.HTMLParser):
    """The data-key cells and the figures of a dumped DOM."""

    def __init__(self):
        super().__init__()
        self.cells, self.images, self._key, self._text = [], [], None, []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "td" and "data-key" in a:
            self._key, self._text = a["data-key"], []
        if tag == "img":
            self.images.append(a)

    def handle_data(self, data):
        if self._key is not None:
            self._text.append(data)

    def handle_endtag(self, tag):
        if tag == "td" and self._key is not None:
            self.cells.append((self._key, "".join(self._text).strip()))
            self._key = None


@pytest.fixture(scope="module")
def chromium():
    if find_chromium() is None:
        pytest.skip("Chromium is not installed (scripts/install.sh installs Debian's chromium)")
    return True


def _page_or_skip(path):
    try:
        return load_page(path)
    except ChromiumError as exc:
        pytest.skip(f"headless Chromium cannot start here: {exc}")


def test_chromium_flags_a_broken_page(chromium, tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><body><img data-figure="x" src="data:image/png;base64,AAAA">'
                    '<div id="render-status"></div><script>console.error("deliberate"); undefinedFunction();'
                    f"</script><script>{_SCRIPT}</script></body></html>")
    load = _page_or_skip(page)
    assert any("deliberate" in line for line in load.console)
    assert any("undefinedFunction is not defined" in line for line in load.console)
    assert load.status["figures"] == "1" and load.status["loaded"] == "0"  # the undecodable figure is caught


@pytest.mark.parametrize("which", ["complete", "ours_missing"])
def test_report_renders_in_chromium(chromium, case, tmp_path, which):
    out = case["out"]
    if which == "ours_missing":
        (tmp_path / "empty").mkdir()
        out = tmp_path / "r"
        compare(case["root"] / "images", out, None, case["root"] / "gt", tmp_path / "empty", case["root"] / "colmap",
                CompareOptions(progress=False))
    data = json.loads((out / "comparison.json").read_text())
    load = _page_or_skip(out / "report.html")
    assert load.console == []
    n = len(data["figures"])
    assert n == 4  # with COLMAP alone too: its path, its errors, its histograms
    assert load.status == {"figures": str(n), "loaded": str(n), "height": load.status["height"]}
    parsed = _Cells()
    parsed.feed(load.dom)
    assert sorted(i["data-figure"] for i in parsed.images) == sorted(f["name"] for f in data["figures"])
    assert all(i.get("data-loaded") == "1" for i in parsed.images)
    keys = {k for k, _ in parsed.cells}
    for key, text in parsed.cells:
        value = resolve(data, key)
        assert text == format_value(value), key
        if isinstance(value, float):
            assert float(text) == pytest.approx(value, rel=6e-4), key
    expected = {"/systems/colmap/vs_gt/pos_err_median", "/systems/colmap/registered", "/systems/colmap/timings/total"}
    expected |= {f"/systems/colmap/vs_gt/per_image/{n}/pos_err" for n in case["names"] if n != "0005.png"}
    if which == "complete":
        expected |= {"/systems/ours/vs_gt/pos_err_median", "/ours_vs_colmap/pos_diff_median",
                     "/systems/ours/vs_gt_check/errors/pos_err_median", "/systems/ours/engine/sigma0"}
        expected |= {f"/systems/ours/vs_gt/per_image/{n}/rot_err_deg" for n in case["names"]}
    assert expected <= keys
    assert len(parsed.cells) > (150 if which == "complete" else 60)
