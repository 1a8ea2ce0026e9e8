"""The comparison as tables, rendered to one self-contained HTML page and to Markdown.

Every number in a table comes from comparison.json: a numeric cell carries ``data-key``, the
JSON pointer (RFC 6901) of its value there, and shows it with 4 significant digits
(:func:`format_value`), so a reader (or a test) can check each against the file. The page's
only script marks, once it has loaded, each figure ``data-loaded="1"`` when the browser decoded
it and fills ``#render-status`` (``data-figures``, ``data-loaded``, ``data-height``).
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass, field

#: Marks a cell without a value.
NA = "n/a"


def pointer(*parts) -> str:
    """The JSON pointer of a value: ``pointer("systems", "ours", "points3D")`` -> ``/systems/ours/points3D``."""
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def resolve(data, ptr: str):
    """The value at a JSON pointer (KeyError / IndexError when it is not there)."""
    node = data
    for part in ptr.split("/")[1:]:
        key = part.replace("~1", "/").replace("~0", "~")
        node = node[int(key)] if isinstance(node, list) else node[key]
    return node


def format_value(value) -> str:
    """How a table shows a value: 4 significant digits, integers whole, None as n/a."""
    if value is None:
        return NA
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else NA
    return str(value)


@dataclass(frozen=True)
class Num:
    """A table cell showing the value at ``key`` of the comparison data."""

    data: dict
    key: str

    @property
    def value(self):
        try:
            return resolve(self.data, self.key)
        except (KeyError, IndexError, TypeError):
            return None


@dataclass
class Table:
    """A titled table: ``rows`` of cells, each a string or a :class:`Num`."""

    title: str
    columns: list[str]
    rows: list[list] = field(default_factory=list)
    note: str = ""


def _cell_html(cell) -> str:
    if isinstance(cell, Num):
        v = cell.value
        if v is None:
            return f'<td class="num na">{NA}</td>'
        return f'<td class="num" data-key="{html.escape(cell.key)}">{html.escape(format_value(v))}</td>'
    return f"<td>{html.escape(str(cell))}</td>"


def table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in t.columns)
    body = "\n".join("<tr>" + "".join(_cell_html(c) for c in row) + "</tr>" for row in t.rows)
    note = f'<p class="note">{html.escape(t.note)}</p>' if t.note else ""
    return f"<h2>{html.escape(t.title)}</h2>\n{note}<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"


def _cell_md(cell) -> str:
    text = format_value(cell.value) if isinstance(cell, Num) else str(cell)
    return text.replace("|", "\\|")


def table_md(t: Table) -> str:
    lines = [f"## {t.title}", ""]
    if t.note:
        lines += [t.note, ""]
    lines.append("| " + " | ".join(t.columns) + " |")
    lines.append("|" + "---|" * len(t.columns))
    lines += ["| " + " | ".join(_cell_md(c) for c in row) + " |" for row in t.rows]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------- content


def tables(data: dict) -> list[Table]:
    """The report's tables, in page order."""
    S = ("ours", "colmap")
    sysd = data["systems"]
    out = []

    def row(label, *path, systems=S):
        return [label] + [Num(data, pointer("systems", s, *path)) for s in systems]

    summary = Table("Summary", ["quantity", "ours", "COLMAP"], note=(
        f"{data['inputs']['images']} images in {data['inputs']['images_dir']}. The largest model of each system is "
        "compared. Mean reprojection error as pycolmap (and sfm evaluate) computes it: the mean over points of "
        "each point's mean error; the other reprojection numbers are over all observations."))
    summary.rows = [
        row("models", "models"),
        row("registered images (largest model)", "registered"),
        row("registered images, of this folder", "registered_of_folder"),
        row("registered images, all models", "registered_all"),
        row("3D points", "points3D"),
        row("observations", "observations"),
        row("mean track length (images per point)", "track_length", "mean"),
        row("median track length", "track_length", "median"),
        row("mean reprojection error (px)", "reprojection", "mean_px"),
        row("median reprojection error per observation (px)", "reprojection", "median_px"),
        row("RMS reprojection error (px)", "reprojection", "rms_px"),
        row("sigma_0 from the residuals, 1 px a priori (px)", "sigma0_residuals"),
        ["sigma_0 of our final adjustment (report.json)", Num(data, pointer("systems", "ours", "engine", "sigma0")), "-"],
        row("total time (s)", "timings", "total"),
    ]
    out.append(summary)

    if data["gt"].get("available"):
        gt = Table("Against the ground truth", ["quantity", "ours", "COLMAP"], note=(
            "Robust similarity from the camera centres of the common images (sfm.evaluation, the numbers of "
            "sfm evaluate), rotation from the cameras; errors in ground-truth units and degrees. Cross-check: "
            "pycolmap.compare_reconstructions on the same models. It aligns by the projection centres alone, which "
            "along a path leave the rotation about it weakly determined: the rotation difference between the two "
            "alignments explains most of the difference in the errors. Our error formulas under pycolmap's own "
            "alignment give pycolmap's errors (last two rows)."))
        gt.rows = [
            row("images of the ground truth", "vs_gt", "images"),
            row("registered, of those", "vs_gt", "registered"),
            row("median camera-centre error", "vs_gt", "pos_err_median"),
            row("max camera-centre error", "vs_gt", "pos_err_max"),
            row("median rotation error (deg)", "vs_gt", "rot_err_median_deg"),
            row("max rotation error (deg)", "vs_gt", "rot_err_max_deg"),
            row("alignment: scale", "vs_gt", "alignment", "scale"),
            row("alignment: inlier cameras", "vs_gt", "alignment", "inliers"),
            row("pycolmap: median camera-centre error", "vs_gt_check", "errors", "pos_err_median"),
            row("pycolmap: median rotation error (deg)", "vs_gt_check", "errors", "rot_err_median_deg"),
            row("largest per-image difference, centre error (ours - pycolmap)", "vs_gt_check", "max_abs_diff_pos"),
            row("largest per-image difference, rotation error (deg)", "vs_gt_check", "max_abs_diff_rot_deg"),
            row("pycolmap alignment: scale / ours", "vs_gt_check", "scale_ratio"),
            row("pycolmap alignment: rotation difference (deg)", "vs_gt_check", "rotation_diff_deg"),
            row("pycolmap alignment: RMS centre displacement", "vs_gt_check", "centre_rms_diff"),
            row("our formulas with pycolmap's alignment: largest centre-error difference", "vs_gt_check",
                "formula_check", "max_abs_diff_pos"),
            row("our formulas with pycolmap's alignment: largest rotation-error difference (deg)", "vs_gt_check",
                "formula_check", "max_abs_diff_rot_deg"),
        ]
        for s in S:
            msg = (sysd[s].get("vs_gt_check") or {}).get("message")
            if msg:
                gt.note += f" {sysd[s]['label']}: {msg}."
            if sysd[s].get("vs_gt_error"):
                gt.note += f" {sysd[s]['label']}: {sysd[s]['vs_gt_error']}."
        out.append(gt)

    ovc = data["ours_vs_colmap"]
    if ovc.get("available"):
        t = Table("Ours against COLMAP", ["quantity", "value"], note=(
            f"Ours aligned to COLMAP by the same robust similarity; distances in {ovc['units']}"
            + (" (COLMAP's scale to the ground truth applied)." if ovc.get("to_gt_scale") is not None else ".")))
        k = lambda *p: Num(data, pointer("ours_vs_colmap", *p))  # noqa: E731
        t.rows = [
            ["common images", k("evaluation", "common")],
            ["median camera-centre difference", k("pos_diff_median")],
            ["max camera-centre difference", k("pos_diff_max")],
            ["median rotation difference (deg)", k("rot_diff_median_deg")],
            ["max rotation difference (deg)", k("rot_diff_max_deg")],
            ["alignment: scale (ours to COLMAP)", k("evaluation", "alignment", "scale")],
            ["alignment: inlier cameras", k("evaluation", "alignment", "inliers")],
            ["pycolmap alignment: scale / ours", k("check", "scale_ratio")],
            ["pycolmap alignment: rotation difference (deg)", k("check", "rotation_diff_deg")],
            ["pycolmap alignment: RMS centre displacement (COLMAP units)", k("check", "centre_rms_diff")],
        ]
        if ovc["check"].get("message"):
            t.note += f" Cross-check: {ovc['check']['message']}."
        out.append(t)

    timing = Table("Time per stage (s)", ["system", "stage", "seconds"], note=(
        "Wall time as each run recorded it (ours: report.json of sfm reconstruct; COLMAP: colmap_run.json). "
        "Other work on the machine makes times vary."))
    for s in S:
        t = sysd[s].get("timings")
        if not t:
            timing.rows.append([sysd[s]["label"], "not recorded", "-"])
            continue
        for stage in t["stages"]:
            timing.rows.append([sysd[s]["label"], stage, Num(data, pointer("systems", s, "timings", "stages", stage))])
        timing.rows.append([sysd[s]["label"], "total", Num(data, pointer("systems", s, "timings", "total"))])
    out.append(timing)

    out.append(_per_image(data))

    unc = Table("Uncertainty of ours", ["quantity", "value"], note=data["ellipses"]["reason"])
    e = lambda *p: Num(data, pointer("systems", "ours", "engine", *p))  # noqa: E731
    unc.rows = [["sigma_0 of the final adjustment", e("sigma0")], ["RMS reprojection error of the adjustment (px)", e("rms_px")],
                ["median point standard deviation (model units)", e("point_std_median")],
                ["gauge of the covariances", (sysd["ours"].get("engine") or {}).get("gauge") or NA]]
    out.append(unc)

    opts = (sysd["colmap"].get("options") or {})
    copt = Table("COLMAP run", ["option", "value"], note=(
        "The options of the COLMAP reference run (all of pycolmap's option values are in comparison.json)."
        if opts else "COLMAP's model was given without a colmap_run.json: its options are not known."))
    for key in ("pycolmap", "matcher", "camera_mode", "intrinsics", "max_num_features", "max_image_size",
                "exhaustive_max_images", "sequential_overlap", "seed", "num_threads"):
        if key in opts:
            copt.rows.append([key, Num(data, pointer("systems", "colmap", "options", key))
                              if isinstance(opts[key], (int, float)) and not isinstance(opts[key], bool) else str(opts[key])])
    out.append(copt)

    inputs = Table("Inputs", ["input", "value"])
    for key in ("images_dir", "camera", "gt", "ours", "colmap", "out_dir"):
        inputs.rows.append([key, data["inputs"].get(key) or "-"])
    for s in S:
        inputs.rows.append([f"{sysd[s]['label']} model compared", sysd[s].get("path") or "-"])
    out.append(inputs)
    return out


def _per_image(data: dict) -> Table:
    sysd, gt_ok = data["systems"], data["gt"].get("available")
    ovc = data["ours_vs_colmap"]
    names = set(data["inputs"]["image_names"])
    for s in ("ours", "colmap"):
        names |= set(sysd[s].get("per_image", {}))
        if sysd[s].get("vs_gt"):
            names |= set(sysd[s]["vs_gt"]["per_image"])
    cols = ["image", "ours", "COLMAP"]
    if gt_ok:
        cols += ["centre error ours", "centre error COLMAP", "rotation error ours (deg)", "rotation error COLMAP (deg)"]
    if ovc.get("available"):
        cols += [f"centre diff ours-COLMAP ({ovc['units']})", "rotation diff (deg)"]
    cols += ["observations ours", "observations COLMAP", "RMS reproj. ours (px)", "RMS reproj. COLMAP (px)",
             "sigma rotation ours (deg)", "sigma t ours (model units)"]
    t = Table("Per image", cols, note=(
        "Registered: + in the compared model, - not. Errors against the ground truth in its units; sigma: "
        "the norms of our pose standard deviations (dw, dt) from report.json, in the gauge stated below."))
    for n in sorted(names):
        r = [n] + ["+" if n in sysd[s].get("per_image", {}) else "-" for s in ("ours", "colmap")]
        if gt_ok:
            r += [Num(data, pointer("systems", s, "vs_gt", "per_image", n, "pos_err")) for s in ("ours", "colmap")]
            r += [Num(data, pointer("systems", s, "vs_gt", "per_image", n, "rot_err_deg")) for s in ("ours", "colmap")]
        if ovc.get("available"):
            r += [Num(data, pointer("ours_vs_colmap", "per_image", n, "pos_diff")),
                  Num(data, pointer("ours_vs_colmap", "per_image", n, "rot_diff_deg"))]
        r += [Num(data, pointer("systems", s, "per_image", n, "observations")) for s in ("ours", "colmap")]
        r += [Num(data, pointer("systems", s, "per_image", n, "reproj_rms_px")) for s in ("ours", "colmap")]
        r += [Num(data, pointer("systems", "ours", "per_image", n, "pose_std_rot_deg")),
              Num(data, pointer("systems", "ours", "per_image", n, "pose_std_t"))]
        t.rows.append(r)
    return t


_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1150px;
       color: #222; line-height: 1.4; padding: 0 16px; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
.meta { color: #666; font-size: 0.9em; }
.summary { background: #f3f7fb; border-left: 4px solid #1f77b4; padding: 8px 16px; }
.missing { background: #fdf1f0; border-left: 4px solid #d62728; padding: 8px 16px; }
.notes { background: #f7f7f2; border-left: 4px solid #999; padding: 8px 16px; font-size: 0.9em; }
table { border-collapse: collapse; font-size: 0.85em; margin: 6px 0 12px 0; }
th, td { border: 1px solid #ddd; padding: 3px 8px; }
th { background: #f4f4f4; text-align: left; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
td.na { color: #aaa; } p.note { color: #555; font-size: 0.88em; margin: 4px 0; }
figure { margin: 12px 0 24px 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.88em; } .scroll { overflow-x: auto; }
pre { background: #f7f7f7; padding: 8px; font-size: 0.8em; overflow-x: auto; }
"""

_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('img[data-figure]'), ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    var good = imgs[i].complete && imgs[i].naturalWidth > 0;
    imgs[i].setAttribute('data-loaded', good ? '1' : '0');
    if (good) { ok++; }
  }
  var s = document.getElementById('render-status');
  s.setAttribute('data-figures', String(imgs.length));
  s.setAttribute('data-loaded', String(ok));
  s.setAttribute('data-height', String(Math.ceil(document.documentElement.scrollHeight)));
});
"""


def _list_html(cls: str, title: str, items: list[str]) -> str:
    if not items:
        return ""
    lis = "".join(f"<li>{html.escape(i)}</li>" for i in items)
    return f'<div class="{cls}"><strong>{html.escape(title)}</strong><ul>{lis}</ul></div>'


def render_html(data: dict, figures: list[dict]) -> str:
    """The self-contained page; ``figures``: ``{name, title, caption, png}`` (PNG bytes)."""
    tabs = tables(data)
    head = tabs[:3] if data["gt"].get("available") else tabs[:2]
    rest = tabs[len(head):]
    figs = "\n".join(
        f'<figure><img data-figure="{html.escape(f["name"])}" alt="{html.escape(f["title"])}" '
        f'src="data:image/png;base64,{base64.b64encode(f["png"]).decode("ascii")}">'
        f"<figcaption>{html.escape(f['caption'])}</figcaption></figure>" for f in figures)
    opts = (data["systems"]["colmap"].get("options") or {})
    details = (f"<details><summary>All options of the COLMAP run</summary><pre>"
               f"{html.escape(json.dumps(opts, indent=1, default=str))}</pre></details>" if opts else "")
    title = f"sfm compare: {data['inputs']['images_dir']}"
    v = data["versions"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<style>{_CSS}</style>
</head><body>
<h1>Ours against COLMAP{' and the ground truth' if data['gt'].get('available') else ''}</h1>
<p class="meta">{html.escape(data['inputs']['images_dir'])} - {data['inputs']['images']} images - made {html.escape(data['created_utc'])}
with python {html.escape(v['python'])}, numpy {html.escape(v['numpy'])}, pycolmap {html.escape(v['pycolmap'])}</p>
<div class="summary"><ul>{''.join(f'<li>{html.escape(s)}</li>' for s in data['summary'])}</ul></div>
{_list_html('missing', 'Missing from this report', data['missing'])}
{_list_html('notes', 'Notes', data['notes'])}
{''.join(table_html(t) for t in head)}
<h2>Figures</h2>
{figs if figs else '<p class="note">No figure: no model to draw.</p>'}
<div class="scroll">{''.join(table_html(t) for t in rest)}</div>
{details}
<div id="render-status" hidden></div>
<script>{_SCRIPT}</script>
</body></html>
"""


def render_md(data: dict, figures: list[dict]) -> str:
    """The report in Markdown, figures linked from ``figures/``."""
    lines = [f"# Ours against COLMAP{' and the ground truth' if data['gt'].get('available') else ''}", "",
             f"{data['inputs']['images_dir']}, {data['inputs']['images']} images, made {data['created_utc']}.", ""]
    lines += [f"- {s}" for s in data["summary"]] + [""]
    if data["missing"]:
        lines += ["**Missing from this report:**", ""] + [f"- {m}" for m in data["missing"]] + [""]
    if data["notes"]:
        lines += ["**Notes:**", ""] + [f"- {m}" for m in data["notes"]] + [""]
    for t in tables(data):
        lines.append(table_md(t))
    if figures:
        lines += ["## Figures", ""]
        for f in figures:
            lines += [f"![{f['title']}]({f['file']})", "", f"*{f['caption']}*", ""]
    return "\n".join(lines)
