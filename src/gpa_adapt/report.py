"""``report.html``: one self-contained page per ``fit`` / ``validate`` run folder.

Read from what the run wrote (``summary.json``, ``config.yaml``, ``logs/**/metrics.csv`` and the plots),
so the page can be rebuilt at any time with :func:`write_report`. It holds the metrics table
(baselines, before, before_gpa, after or eval: trajectory and depth, pooled and per sequence), the
top-down trajectory plots, the depth strips (image, ground truth, prediction, per-pixel error) before
and after, the learning curves and the resolved recipe. Images are inlined as ``data:`` URIs and the
curves are inline SVG: no network, no scripts. Every number in a table carries its summary key and
exact value (``data-key="after.depth.abs_rel" data-value="0.4361..."``), so the page can be checked
against ``summary.json``.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from gpa_adapt.errors import DataError
from gpa_adapt.files import atomic_write_text

__all__ = [
    "CURVE_COLUMNS",
    "DEPTH_COLUMNS",
    "READINGS",
    "TRAJECTORY_COLUMNS",
    "render_report",
    "write_report",
]

READINGS = ("before", "before_gpa", "eval", "after")
"""Network readings in table order (after the baselines); ``eval`` is what ``validate`` scores."""

READING_NOTES = {
    "before": "unadapted network, VGGT's own heads",
    "before_gpa": "unadapted network, read through the GPA heads",
    "eval": "the model as given (validate)",
    "after": "adapted network",
}
PLOT_TAGS = {"eval": "validate"}
"""Reading -> the tag of its plot files when the two differ."""

TRAJECTORY_COLUMNS = (
    ("ate_rmse", "ATE rmse (m)"),
    ("rpe_trans_rmse", "RPE trans (m)"),
    ("rpe_rot_rmse", "RPE rot (deg)"),
)
DEPTH_COLUMNS = (
    ("abs_rel", "AbsRel"),
    ("sq_rel", "SqRel"),
    ("rmse", "RMSE (m)"),
    ("rmse_log", "RMSE log"),
    ("a1", "δ<1.25"),
    ("a2", "δ<1.25²"),
    ("a3", "δ<1.25³"),
)
CURVE_COLUMNS = (
    "train/loss",
    "train/photo",
    "train/geo",
    "train/smooth",
    "train/conf",
    "train/recon",
    "train/automask_fraction",
    "train/valid_fraction",
)
"""Logged columns drawn as learning curves (when present with two or more points), with their ``val/``
counterparts and the first learning rate."""

STYLE = """
body{font:14px/1.45 system-ui,sans-serif;margin:24px auto;max-width:1180px;color:#222;padding:0 16px}
h1{font-size:22px;margin:0 0 4px} h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:6px 0 4px} th,td{padding:3px 9px;border-bottom:1px solid #eee}
th{background:#f4f4f4;font-weight:600;text-align:center}
td{text-align:right;font-variant-numeric:tabular-nums}
td.name{text-align:left} td.na{color:#aaa;text-align:center} tr.net td.name{font-weight:600}
th.group{border-bottom:2px solid #bbb} .meta,.note{color:#555} .note{font-size:13px;max-width:980px}
figure{display:inline-block;margin:6px 14px 10px 0;vertical-align:top} figcaption{font-size:13px;color:#444}
img{max-width:100%} figure.traj img{width:480px} figure.strip img{width:880px;image-rendering:pixelated}
pre{background:#f7f7f7;padding:10px;font-size:12px;overflow:auto}
svg{background:#fff;border:1px solid #ddd}
"""


def _lookup(summary: Mapping[str, Any], key: str) -> Any:
    value: Any = summary
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    return value


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return None if math.isnan(value) else float(value)


def _cell(summary: Mapping[str, Any], key: str) -> str:
    value = _number(_lookup(summary, key))
    if value is None:
        return '<td class="na">—</td>'
    return f'<td data-key="{html.escape(key)}" data-value="{value!r}">{value:.4f}</td>'


def _rows(summary: Mapping[str, Any]) -> list[tuple[str, str, str]]:
    """``(label, key prefix, css class)`` of every reading the summary holds, baselines first."""
    rows = [(f"{name} (baseline)", f"baselines.{name}", "baseline") for name in summary.get("baselines", {})]
    rows += [(f"{name}", name, "net") for name in READINGS if isinstance(summary.get(name), Mapping)]
    return rows


def metrics_table(summary: Mapping[str, Any], sequence: str | None = None) -> str:
    """The metrics table, pooled over all sequences or for one ``sequence``."""
    rows = _rows(summary)
    if not rows:
        return '<p class="note">No readings were scored (the recipe has no eval.sequences).</p>'
    head = (
        '<tr><th rowspan="2">reading</th>'
        f'<th class="group" colspan="{len(TRAJECTORY_COLUMNS)}">trajectory (Sim(3)-aligned)</th>'
        f'<th class="group" colspan="{len(DEPTH_COLUMNS)}">depth (Eigen et al., Monodepth2 protocol)</th>'
        '<th rowspan="2">depth frames</th></tr><tr>'
        + "".join(f"<th>{html.escape(label)}</th>" for _, label in (*TRAJECTORY_COLUMNS, *DEPTH_COLUMNS))
        + "</tr>"
    )
    body = []
    for label, prefix, kind in rows:
        base = prefix if sequence is None else f"{prefix}.sequences.{sequence}"
        note = READING_NOTES.get(prefix, "")
        name = f'<td class="name" title="{html.escape(note)}">{html.escape(label)}</td>'
        cells = [_cell(summary, f"{base}.{key}") for key, _ in TRAJECTORY_COLUMNS]
        cells += [_cell(summary, f"{base}.depth.{key}") for key, _ in DEPTH_COLUMNS]
        frames = _lookup(summary, f"{base}.depth.frames")
        cells.append(f"<td>{int(frames)}</td>" if isinstance(frames, int) else '<td class="na">—</td>')
        body.append(f'<tr class="{kind}" data-reading="{html.escape(prefix)}">{name}{"".join(cells)}</tr>')
    table_id = "metrics" if sequence is None else f"metrics-{_slug(sequence)}"
    return f'<table id="{table_id}"><thead>{head}</thead><tbody>{"".join(body)}</tbody></table>'


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in text)


def _image(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _figures(run_dir: Path, names: Iterable[str], readings: Iterable[str], suffix: str, kind: str) -> str:
    figures = []
    for name in names:
        for reading in readings:
            tag = PLOT_TAGS.get(reading, reading)
            path = run_dir / f"{tag}_{name}{suffix}.png"
            if path.is_file():
                caption = f"{reading} — {name}"
                image = _image(path, caption)
                figures.append(
                    f'<figure class="{kind}">{image}<figcaption>{html.escape(caption)}</figcaption></figure>'
                )
    return "".join(figures)


def read_metrics_logs(run_dir: Path) -> dict[str, list[tuple[float, float]]]:
    """``{column: [(step, value), ...]}`` from ``logs/metrics.csv`` and every ``logs/*/metrics.csv``."""
    files = sorted((run_dir / "logs").glob("**/metrics.csv"), key=lambda p: (len(p.parts), str(p)))
    series: dict[str, list[tuple[float, float]]] = {}
    for path in files:
        with open(path, newline="", encoding="utf-8") as handle:
            for row in csv.DictReader(handle):
                try:
                    step = float(row.get("step") or "nan")
                except ValueError:
                    continue
                for column, text in row.items():
                    if column in ("step", "epoch") or not text:
                        continue
                    try:
                        value = float(text)
                    except ValueError:
                        continue
                    if math.isfinite(step) and math.isfinite(value):
                        series.setdefault(column, []).append((step, value))
    return {column: sorted(points) for column, points in series.items()}


def _curve_columns(series: Mapping[str, Any]) -> list[str]:
    wanted = [*CURVE_COLUMNS, *(f"val/{c.split('/', 1)[1]}" for c in CURVE_COLUMNS)]
    wanted += sorted(c for c in series if c.startswith("lr-"))[:1]
    return [c for c in wanted if len(series.get(c, ())) >= 2]


def svg_curve(title: str, points: list[tuple[float, float]], width: int = 330, height: int = 170) -> str:
    """A line chart of ``points`` as inline SVG, with the step and value ranges written on the axes."""
    left, right, top, bottom = 52, 10, 22, 26
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    x0, y0 = min(xs), min(ys)
    x1 = max(xs) if max(xs) > x0 else x0 + 1.0
    y1 = max(ys) if max(ys) > y0 else y0 + max(abs(y0) * 0.1, 1e-12)
    sx = (width - left - right) / (x1 - x0)
    sy = (height - top - bottom) / (y1 - y0)
    pixels = [(left + (x - x0) * sx, height - bottom - (y - y0) * sy) for x, y in points]
    coords = " ".join(f"{u:.1f},{v:.1f}" for u, v in pixels)
    mark = (
        f'<circle cx="{pixels[0][0]:.1f}" cy="{pixels[0][1]:.1f}" r="3" fill="#c22"/>'
        if len(pixels) == 1
        else ""
    )
    return (
        f'<svg width="{width}" height="{height}" role="img">'
        f"<title>{html.escape(title)}</title>"
        f'<text x="{left}" y="15" font-size="12" font-weight="600">{html.escape(title)}</text>'
        f'<line x1="{left}" y1="{height - bottom}" x2="{width - right}" y2="{height - bottom}"'
        ' stroke="#999"/>'
        f'<line x1="{left}" y1="{top}" x2="{left}" y2="{height - bottom}" stroke="#999"/>'
        f'<text x="{left - 4}" y="{top + 9}" font-size="10" text-anchor="end">{y1:.4g}</text>'
        f'<text x="{left - 4}" y="{height - bottom}" font-size="10" text-anchor="end">{y0:.4g}</text>'
        f'<text x="{left}" y="{height - 8}" font-size="10">step {x0:g}</text>'
        f'<text x="{width - right}" y="{height - 8}" font-size="10" text-anchor="end">{x1:g}</text>'
        f'<polyline fill="none" stroke="#c22" stroke-width="1.5" points="{coords}"/>{mark}</svg>'
    )


def _sequence_names(summary: Mapping[str, Any]) -> list[str]:
    names: list[str] = []
    for _, prefix, _ in _rows(summary):
        for name in _lookup(summary, f"{prefix}.sequences") or {}:
            if name not in names:
                names.append(name)
    return names


def _meta(summary: Mapping[str, Any], run_dir: Path) -> str:
    parts = [f"run folder <code>{html.escape(str(run_dir))}</code>"]
    for key, label in (
        ("global_step", "steps"),
        ("effective_steps", "effective steps"),
        ("checkpoint", "checkpoint"),
    ):
        value = summary.get(key)
        if value is None:
            continue
        if key == "checkpoint" and Path(str(value)).resolve().parent == run_dir.resolve():
            value = Path(str(value)).name  # inside the run folder: its name says it
        parts.append(f"{label} <code>{html.escape(str(value))}</code>")
    return '<p class="meta">' + " · ".join(parts) + "</p>"


def _depth_note(summary: Mapping[str, Any]) -> str:
    scaling = next(
        (
            _lookup(summary, f"{p}.depth.scaling")
            for _, p, _ in _rows(summary)
            if _lookup(summary, f"{p}.depth")
        ),
        None,
    )
    if scaling is None:
        return "No evaluation sequence has ground-truth depth, so depth is not scored."
    return (
        f"Depth: Eigen et al.'s metrics as Monodepth2 reports them ({html.escape(str(scaling))} scaling: each"
        " frame's prediction multiplied by median(GT)/median(prediction) over its valid pixels unless the"
        " recipe says otherwise; valid pixels 1e-3 m &lt; GT &lt; eval.depth_max; the mean over frames)."
        " Ground truth is compared at the resolution the network saw, resampled by nearest neighbour."
        " The baselines predict no depth (—)."
    )


def render_report(run_dir: str | os.PathLike[str], summary: Mapping[str, Any] | None = None) -> str:
    """The page's HTML for ``run_dir`` (``summary`` default: ``run_dir/summary.json``)."""
    run_dir = Path(run_dir)
    if summary is None:
        path = run_dir / "summary.json"
        if not path.is_file():
            raise DataError(f"run folder {run_dir} has no summary.json to build report.html from")
        summary = json.loads(path.read_text(encoding="utf-8"))
    names = _sequence_names(summary)
    readings = [prefix for _, prefix, kind in _rows(summary) if kind == "net"]
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>gpa-adapt run report — {html.escape(run_dir.name)}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>gpa-adapt run report: {html.escape(run_dir.name)}</h1>",
        _meta(summary, run_dir),
        "<h2>Metrics</h2>",
        '<p class="note">Pooled over all frames of all evaluation sequences. before = the unadapted'
        " network read with VGGT's heads; before_gpa = the same network through the GPA heads; after ="
        " the adapted network; baselines = constant velocity and a classical OpenCV VO. Trajectories are"
        f" Sim(3)-aligned to the ground truth per sequence. {_depth_note(summary)}</p>",
        metrics_table(summary),
    ]
    if len(names) > 1:
        for name in names:
            parts += [f"<h3>{html.escape(name)}</h3>", metrics_table(summary, name)]
    trajectories = _figures(run_dir, names, readings, "", "traj")
    if trajectories:
        parts += [
            "<h2>Trajectories</h2>",
            '<p class="note">Top-down (x–z), aligned to the ground truth. The estimate is one chained line;'
            " x marks where the next window takes over, o the first pose (see each plot's legend).</p>",
            trajectories,
        ]
    strips = _figures(run_dir, names, readings, "_depth", "strip")
    if strips:
        parts += [
            "<h2>Depth against ground truth</h2>",
            '<p class="note">Each row one frame: image | ground truth | prediction, scaled as the metrics'
            " scale it | per-pixel absolute relative error |pred − GT| / GT (dark blue 0, yellow 0.5 and"
            " above; black: no ground truth). Depth colours share one inverse-depth scale per strip.</p>",
            strips,
        ]
    series = read_metrics_logs(run_dir) if (run_dir / "logs").is_dir() else {}
    columns = _curve_columns(series)
    parts.append("<h2>Learning curves</h2>")
    if columns:
        parts.append('<p class="note">From logs/metrics.csv, by optimizer step.</p>')
        parts += [svg_curve(column, series[column]) for column in columns]
    else:
        parts.append('<p class="note">No training steps were logged (validate, or logging off).</p>')
    config = run_dir / "config.yaml"
    if config.is_file():
        recipe_text = config.read_text(encoding="utf-8")
    elif isinstance(summary.get("recipe"), Mapping):
        recipe_text = yaml.safe_dump(dict(summary["recipe"]), sort_keys=False)
    else:
        recipe_text = None
    if recipe_text is not None:
        parts += ["<h2>Resolved recipe</h2>", f"<pre>{html.escape(recipe_text)}</pre>"]
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_report(run_dir: str | os.PathLike[str], summary: Mapping[str, Any] | None = None) -> Path:
    """Write ``run_dir/report.html`` (atomically) and return its path."""
    return atomic_write_text(Path(run_dir) / "report.html", render_report(run_dir, summary))
