"""The comparison report of ``sfm compare``: figures, HTML and Markdown, and a headless-browser check.

- :mod:`sfm.report.figures`: the matplotlib figures (PNG bytes).
- :mod:`sfm.report.render`: the tables, the self-contained ``report.html`` and ``report.md``.
- :mod:`sfm.report.chromium`: load a page in headless Chromium (console errors, figures
  decoded) and take screenshots.
"""

from __future__ import annotations

from pathlib import Path

from sfm.io_utils import atomic_path, write_text_atomic

#: name, title, caption of each figure, in page order.
FIGURES = (
    ("top_view", "Top view of the camera paths and points",
     "Both systems' cameras (in file-name order) and a sample of their points, in the frame of the ground "
     "truth (else COLMAP's), seen from above."),
    ("image_errors", "Per-image errors",
     "Per image: camera-centre and rotation error against the ground truth (without one: the difference "
     "between ours and COLMAP after the alignment)."),
    ("residuals", "Reprojection error histogram",
     "Reprojection errors of every observation of the delivered models, on common bins."),
    ("track_lengths", "Track length histogram",
     "Number of images observing each 3D point."),
)


def write_reports(out: Path, data: dict, scene: dict, options) -> dict:
    """Make the figures, write ``figures/*.png``, ``report.html`` and ``report.md``; sets ``data["figures"]``."""
    from sfm.report import figures as F
    from sfm.report.render import render_html, render_md

    makers = {"top_view": lambda: F.top_view(scene, data, options.max_plot_points, options.seed),
              "image_errors": lambda: F.error_bars(data),
              "residuals": lambda: F.residual_histogram(data),
              "track_lengths": lambda: F.track_length_histogram(data)}
    figs = []
    for name, title, caption in FIGURES:
        png = makers[name]()
        if png is None:
            continue
        path = out / "figures" / f"{name}.png"
        with atomic_path(path) as tmp:
            tmp.write_bytes(png)
        figs.append({"name": name, "title": title, "caption": caption, "file": f"figures/{name}.png", "png": png})
    data["figures"] = [{k: f[k] for k in ("name", "title", "file")} for f in figs]
    write_text_atomic(out / "report.html", render_html(data, figs))
    write_text_atomic(out / "report.md", render_md(data, figs))
    return {"html": out / "report.html", "md": out / "report.md", "figures": [out / f["file"] for f in figs]}
