"""report.html: self-contained, rendered by a real headless Chromium, numbers equal to summary.json."""

from __future__ import annotations

import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from gpa_adapt.cli import main
from gpa_adapt.report import DEPTH_COLUMNS, TRAJECTORY_COLUMNS, render_report, svg_curve

SPEC = "synth:clear?frames=8&seed=3&size=28x56"
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def browser() -> str | None:
    return next((path for name in BROWSERS if (path := shutil.which(name))), None)


def headless(*args: str) -> subprocess.CompletedProcess:
    command = [browser(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)


class Cells(HTMLParser):
    """Every ``<td data-key=...>``: its key, exact value and printed text; and every URL-bearing attribute."""

    def __init__(self) -> None:
        super().__init__()
        self.cells: dict[str, tuple[float, str]] = {}
        self.urls: list[str] = []
        self.tags: set[str] = set()
        self._open: tuple[str, float] | None = None
        self._text: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.add(tag)
        self.urls += [attrs[a] for a in ("src", "href") if a in attrs]
        if tag == "td" and "data-key" in attrs:
            self._open, self._text = (attrs["data-key"], float(attrs["data-value"])), []

    def handle_data(self, data):
        if self._open is not None:
            self._text.append(data)

    def handle_endtag(self, tag):
        if tag == "td" and self._open is not None:
            key, value = self._open
            self.cells[key] = (value, "".join(self._text).strip())
            self._open = None


def lookup(summary: dict, key: str):
    for part in key.split("."):
        summary = summary[part]
    return summary


@pytest.fixture(scope="module")
def validate_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "validate"
    args = ["validate", "--recipe", "tiny", "--out", str(out), f"eval.sequences=[{SPEC}]", "eval.plot=true"]
    assert main(args) == 0
    return out


def test_validate_writes_summary_with_depth_and_a_self_contained_report(validate_run):
    summary = json.loads((validate_run / "summary.json").read_text())
    depth = summary["eval"]["depth"]
    assert depth["frames"] == 8 and depth["scaling"] == "median"
    assert 0 < depth["abs_rel"] < 2 and 0 <= depth["a1"] <= depth["a2"] <= depth["a3"] <= 1
    assert summary["eval"]["sequences"]["synth-clear-seed3"]["depth"]["abs_rel"] == depth["abs_rel"]
    assert "depth" not in summary["baselines"]["constant_velocity"]
    page = (validate_run / "report.html").read_text()
    assert "depth_scaling: median" in page.split("Resolved recipe")[1]  # the recipe, from summary.json
    parser = Cells()
    parser.feed(page)
    assert parser.urls and all(url.startswith("data:image/png;base64,") for url in parser.urls)
    assert not parser.tags & {"script", "link", "iframe", "object"}
    assert "eval.depth.abs_rel" in parser.cells and "baselines.opencv_vo.ate_rmse" in parser.cells
    assert not any(key.startswith("baselines.") and ".depth." in key for key in parser.cells)


@pytest.mark.skipif(browser() is None, reason="no headless Chromium on this machine (CI installs it)")
def test_report_renders_in_headless_chromium_with_the_numbers_of_summary_json(validate_run, tmp_path):
    summary = json.loads((validate_run / "summary.json").read_text())
    page = (validate_run / "report.html").as_uri()
    dom = headless("--dump-dom", page)
    assert dom.returncode == 0, dom.stderr[-2000:]
    parser = Cells()
    parser.feed(dom.stdout)
    expected = [
        f"{prefix}.{key}"
        for prefix in ("eval", "baselines.constant_velocity", "baselines.opencv_vo")
        for key, _ in TRAJECTORY_COLUMNS
    ] + [f"eval.depth.{key}" for key, _ in DEPTH_COLUMNS]
    assert set(expected) <= set(parser.cells)
    for key, (value, text) in parser.cells.items():
        assert value == lookup(summary, key), key
        assert text == f"{lookup(summary, key):.4f}", key
    shot = tmp_path / "page.png"
    rendered = headless("--window-size=1200,1400", f"--screenshot={shot}", page)
    assert rendered.returncode == 0 and shot.is_file(), rendered.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (1400, 1200)
    assert (image < 200).any(axis=2).mean() > 0.02  # text, table and plots were drawn, not a blank page


def test_report_of_a_fit_summary_lists_every_reading_and_skips_missing_depth(tmp_path):
    reading = {"ate_rmse": 1.5, "rpe_trans_rmse": 0.5, "rpe_rot_rmse": 2.0, "sequences": {}}
    summary = {
        "baselines": {"constant_velocity": dict(reading, ate_rmse=2.25)},
        "before": dict(reading, depth={key: 0.25 for key, _ in DEPTH_COLUMNS} | {"frames": 3}),
        "before_gpa": dict(reading),
        "after": dict(reading, ate_rmse=float("nan")),
    }
    parser = Cells()
    parser.feed(render_report(tmp_path, summary))
    assert parser.cells["baselines.constant_velocity.ate_rmse"] == (2.25, "2.2500")
    assert parser.cells["before.depth.abs_rel"] == (0.25, "0.2500")
    assert "before_gpa.depth.abs_rel" not in parser.cells and "after.ate_rmse" not in parser.cells
    assert "before_gpa.ate_rmse" in parser.cells


def test_learning_curve_svg_spans_its_box():
    svg = svg_curve("train/loss", [(0.0, 1.0), (5.0, 0.5), (10.0, 0.25)], width=300, height=150)
    points = svg.split('points="')[1].split('"')[0].split()
    xy = np.array([[float(v) for v in p.split(",")] for p in points])
    assert xy[0, 0] < xy[-1, 0] and xy[0, 1] < xy[-1, 1]  # steps grow to the right, the loss falls down
    assert xy[:, 0].min() >= 0 and xy[:, 0].max() <= 300 and xy[:, 1].min() >= 0 and xy[:, 1].max() <= 150
    assert "train/loss" in svg and "<polyline" in svg


def test_report_without_summary_is_a_clear_error(tmp_path):
    from gpa_adapt.errors import DataError

    with pytest.raises(DataError, match=r"no summary\.json"):
        render_report(Path(tmp_path))
