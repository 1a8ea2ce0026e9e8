"""Rebuild the bundled samples from the full data sets in ``../shared/datasets``.

Usage::

    python datasets/make_samples.py [--shared ../shared/datasets]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import pycolmap

from sfm.geometry.camera import Camera, read_cameras_txt, write_cameras_txt

HERE = Path(__file__).resolve().parent
FOUNTAIN_IMAGES = [f"{i:04d}.jpg" for i in range(2, 8)]
FOUNTAIN_SIZE = (1024, 683)


def make_fountain(shared: Path) -> Path:
    """The fountain sample: six images at 1024 px with scaled intrinsics and the reference poses."""
    src = shared / "strecha_fountain-P11"
    dst = HERE / "fountain_sample"
    (dst / "images").mkdir(parents=True, exist_ok=True)
    (dst / "gt").mkdir(exist_ok=True)
    cam = read_cameras_txt(src / "cameras.txt")[1]
    w, h = FOUNTAIN_SIZE
    sx, sy = w / cam.width, h / cam.height
    fx, fy, cx, cy = cam.params
    small = Camera.pinhole(fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5, w, h)
    for name in FOUNTAIN_IMAGES:
        image = cv2.imread(str(src / "images" / name))
        if image is None:
            raise SystemExit(f"{src / 'images' / name}: cannot read")
        cv2.imwrite(str(dst / "images" / name), cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
    write_cameras_txt(dst / "cameras.txt", {1: small})
    gt = pycolmap.Reconstruction(str(src / "gt"))
    out = pycolmap.Reconstruction()
    out.add_camera_with_trivial_rig(small.to_pycolmap())
    for image_id, name in enumerate(FOUNTAIN_IMAGES, start=1):
        pose = gt.find_image_with_name(name).cam_from_world()
        out.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id), pose)
    out.write_text(str(dst / "gt"))
    return dst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--shared", type=Path, default=HERE.parent.parent / "shared" / "datasets")
    args = parser.parse_args()
    print(make_fountain(args.shared))


if __name__ == "__main__":
    main()
