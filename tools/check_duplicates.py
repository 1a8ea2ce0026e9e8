"""The duplicate test (:mod:`sfm.duplicates`) on image folders: the image motion it measures between
every two images of one size (the smallest over the folder, and the median of each image to the
next in natural name order) and what it would leave out.

    python tools/check_duplicates.py ../shared/datasets/*/images [--shifts]

``--shifts`` also measures the motion the test finds for the first image of the first folder moved
by known sub-pixel shifts, with noise and another exposure (what a camera standing still gives).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from matching.image_io import load_image  # noqa: E402
from sfm.duplicates import DuplicateOptions, Fingerprint, _shrink, find_duplicates, fingerprint, image_motion  # noqa: E402
from sfm.inputs import list_images  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--shifts", action="store_true")
    args = parser.parse_args(argv)
    opt = DuplicateOptions()
    print("| folder | images | smallest motion between two images (px) | median to the next image (px) | left out | seconds (find) |")
    print("|---|---|---|---|---|---|")
    first = None
    for folder in args.folders:
        paths = list_images(folder).images
        grays = [load_image(p).gray for p in paths]
        prints = [fingerprint(p, g, opt) for p, g in zip(paths, grays)]
        first = grays[0] if first is None else first
        motion, nxt = [], []
        for i in range(len(prints)):
            for j in range(i + 1, len(prints)):
                a, b = prints[i], prints[j]
                if a.shape == b.shape:
                    shift, residual = image_motion(a.thumbnail, b.thumbnail)
                    motion.append((shift + residual) * max(a.shape) / max(a.thumbnail.shape))
                    if j == i + 1:
                        nxt.append(motion[-1])
        t0 = time.perf_counter()
        found = find_duplicates([p.name for p in paths], prints, opt)
        seconds = time.perf_counter() - t0
        name = folder.parent.name if folder.name == "images" else folder.name
        low = f"{min(motion):.1f}" if motion else "no two of one size"
        med = f"{np.median(nxt):.1f}" if nxt else "-"
        print(f"| {name} | {len(paths)} | {low} | {med} | {len(found)} | {seconds:.2f} |")
    if args.shifts and first is not None:
        rng = np.random.default_rng(0)
        h, w = first.shape
        print("\n| shift (px) | measured motion (px) | near-identical |")
        print("|---|---|---|")
        for shift in (0.0, 0.25, 0.5, 1.0, 2.0, 5.0):
            moved = cv2.warpAffine(first, np.array([[1.0, 0, shift], [0, 1.0, 0]]), (w, h), flags=cv2.INTER_CUBIC,
                                   borderMode=cv2.BORDER_REFLECT)
            moved = 1.1 * moved + 0.02 + rng.normal(0.0, 2.0 / 255, moved.shape)
            a, b = _shrink(first, opt.thumbnail_px), _shrink(moved, opt.thumbnail_px)
            s, r = image_motion(a, b)
            m = (s + r) * max(h, w) / max(a.shape)
            dup = bool(find_duplicates(["a", "b"], [Fingerprint("1", (h, w), a), Fingerprint("2", (h, w), b)], opt))
            print(f"| {shift} | {m:.2f} | {'yes' if dup else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
