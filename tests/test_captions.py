"""Every caption against its figure: each figure of the Snakemake report (``workflow/report/*.rst``)
and of REPORT.md (:mod:`nbv.report`'s notes), built from small hand-made inputs, is read back from
its PNG (:func:`nbv.figures.figure_labels`: titles, axis labels, legend entries, stacked bars,
each panel's row and column, read from the figure's own artists) and each claim of its caption is
matched against those labels: which protocol is the top row, what the bars are stacked by, which
colour is which voxel, which line style is which set. Also: the 30 object colours are pairwise
distinct, no text of any figure is clipped or runs over another, Table 1's HTML page holds the
CSV's cells, and the same inputs give the same bytes."""

from __future__ import annotations

import colorsys
import html.parser
import itertools
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from nbv import figures as F
from nbv import report as R
from nbv.figures import PALETTE, PROTOCOLS, figure_labels, object_style

from .test_evaluate import fake_eval_dirs

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = [f"{i:03d}_object_{i}" for i in range(30)]
PLANNERS = ["nbvnet", "unknown_voxels"]


def caption(name: str) -> str:
    """``workflow/report/<name>.rst`` on one line (whitespace runs as one space)."""
    return " ".join((ROOT / "workflow" / "report" / f"{name}.rst").read_text().split())


def report_outputs() -> dict[str, str]:
    """{file name: caption name} of every output the rules mark for the report."""
    text = "\n".join(p.read_text() for p in sorted((ROOT / "workflow" / "rules").glob("*.smk")))
    found = re.findall(r'report\(\s*"([^"]+)",\s*caption="\.\./report/(\w+)\.rst"', text)
    assert found, "no report(...) output found in workflow/rules"
    return {Path(path).name: cap for path, cap in found}


def hue_name(hex_colour: str) -> str:
    r, g, b = (int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5))
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    if s < 0.2:
        return "grey" if v < 0.9 else "white"
    deg = 360 * h
    for name, hi in (("red", 15), ("orange", 45), ("yellow", 70), ("green", 170), ("blue", 260),
                     ("purple", 345), ("red", 361)):
        if deg < hi:
            return name


def lab(hex_colours) -> np.ndarray:
    """sRGB (D65) to CIELAB."""
    rgb = np.array([[int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)] for c in hex_colours])
    lin = np.where(rgb > 0.04045, ((rgb + 0.055) / 1.055) ** 2.4, rgb / 12.92)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = lin @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], 1)


def build(out: Path) -> dict[str, Path]:
    """Every figure function on hand-made inputs, into ``out``: {file name: path}."""
    from nbv.benchmark import compute, plot_benchmark
    from nbv.shards import quantise

    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    # the dataset: 30 objects' class counts, reconstruction lengths, one grid of 5 objects
    h = pd.DataFrame(rng.integers(0, 20, (30, 14)), columns=[f"c{i}" for i in range(14)])
    h.insert(0, "object", OBJECTS)
    total = pd.DataFrame([["TOTAL", *h.iloc[:, 1:].sum().tolist()]], columns=h.columns)
    tabs = {"class_histogram": pd.concat([h, total]),
            "iterations_histogram": pd.DataFrame({"iterations": [3, 4, 5],
                                                  "reconstructions": [5, 9, 2]})}
    g = np.full((32,) * 3, 0.5)
    g[10:20, 10:20, 10:20] = 0.9
    g[:5] = 0.1
    shards = [SimpleNamespace(n=1, grids=quantise(g)[None], meta={"object": o},
                              fields={"iteration": np.array([0])}, labels=np.array([i + 2]))
              for i, o in enumerate(OBJECTS[:5])]
    F.dataset_figures(shards, tabs, out, preset="quick")
    # training: two networks, two seeds each
    ms = [{"model": m, "seed": s, "split": {"kind": "example"},
           "history": {"epoch": [1, 2, 3], "test_acc": [.2, .3, .4 + s / 10],
                       "train_acc": [.3, .4, .6]}} for m in ("nbvnet", "voxnet") for s in (0, 1)]
    F.plot_training_curves(ms, out, preset="quick")
    F.save_confusion(out, rng.integers(0, 30, (14, 14)),
                     "nbvnet (quick preset): example-split test set, epoch 11 (acc 0.462)")
    # the evaluation: two objects (REPORT.md, Table 1, Figs. 6 and 7) and one object's curves
    dirs = fake_eval_dirs(out)
    R.build_report(None, dirs, out / "REPORT.md")
    F.plot_object_coverage(dirs[0] / "steps.csv", out / "coverage.png", "006_mustard_bottle")
    # the benchmark: three objects, three planners
    curves = {"net": [50, 80, 90, 96], "unknown_voxels": [50, 82, 91, 95],
              "random": [50, 70, 80, 90]}
    sums = [{"object": o, "budget": 3, "n_episodes": 2, "planners": {
        p: {"budget": {"k": 3, "coverage_mean": [c + j for c in v]}} for p, v in curves.items()}}
        for j, o in enumerate(("a", "b", "c"))]
    plot_benchmark(compute(sums, resamples=200), out / "benchmark.png")
    files = {p.name: p for p in out.glob("*.png")}
    files.update({p.name: p for p in (out / "report").glob("*")})
    return files


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build(tmp_path_factory.mktemp("figures"))


@pytest.fixture(scope="module")
def labels(built):
    return {name: figure_labels(p) for name, p in built.items() if name.endswith(".png")}


# each report figure and the test of its caption
CHECKED = {"class_histogram.png": "class_histogram",
           "iterations_histogram.png": "iterations_histogram", "grids.png": "grids",
           "coverage.png": "coverage", "curves.png": "fig5", "fig6_coverage.png": "fig6",
           "fig7_grids.png": "fig7", "benchmark.png": "benchmark_figure"}


def test_every_report_figure_is_built_here_and_its_caption_checked(labels):
    outs = report_outputs()
    figures = {f: c for f, c in outs.items() if f.endswith(".png")}
    assert figures == CHECKED                   # a new report figure needs its check below
    assert set(figures) <= set(labels)
    for c in outs.values():
        assert caption(c)                       # every caption file exists and says something


def _protocol(words: str) -> str:
    """A caption's name of a protocol -> the word of it in the figure's panel titles."""
    return {"fixed budget": PROTOCOLS["budget"], "paper's protocol": PROTOCOLS["paper"]}[words]


@pytest.mark.parametrize("text", [caption("fig6"), R.FIG6_NOTE], ids=["rst", "REPORT.md"])
def test_fig6_rows_are_the_protocols_the_caption_names(labels, text):
    m = re.search(r"top row the (fixed budget|paper's protocol), bottom row the "
                  r"(fixed budget|paper's protocol)", text)
    assert m, text
    top, bottom = _protocol(m[1]), _protocol(m[2])
    assert top != bottom
    panels = labels["fig6_coverage.png"]["panels"]
    rows = {r: [p["title"] for p in panels if p["row"] == r] for r in (0, 1)}
    assert len(rows[0]) == len(rows[1]) == 2                 # two objects, two rows
    assert all(t.endswith(top) for t in rows[0]) and all(t.endswith(bottom) for t in rows[1])
    # one column per object, the object named in both of its panels
    for col, obj in enumerate(("006_mustard_bottle", "toy")):
        assert [p["title"].split("\n")[0] for p in panels if p["col"] == col] == [obj, obj]
    assert "one column per" in text and "object" in text
    for p in panels:
        assert p["ylabel"] == "coverage (%)"
        assert p["xlabel"] == "next-best views after the initial view"
    assert "next-best views" in text and "standard deviation" in text
    assert "s.d." in labels["fig6_coverage.png"]["suptitle"]
    legend = labels["fig6_coverage.png"]["legends"][0]
    assert {e["label"] for e in legend["entries"]} == set(PLANNERS)   # every planner


def test_object_coverage_panels_are_the_protocols_the_caption_names(labels):
    text = caption("coverage")
    m = re.search(r"left the (fixed budget|paper's protocol), right the "
                  r"(fixed budget|paper's protocol)", text)
    assert m, text
    panels = sorted(labels["coverage.png"]["panels"], key=lambda p: p["col"])
    assert [p["title"] for p in panels] == [f"006_mustard_bottle: {_protocol(m[1])}",
                                            f"006_mustard_bottle: {_protocol(m[2])}"]
    assert "after the initial view" in text
    assert all(p["xlabel"] == "next-best views after the initial view" for p in panels)
    assert all(p["ylabel"] == "coverage (%)" for p in panels) and "percent" in text
    assert "every planner" in text
    assert {e["label"] for e in labels["coverage.png"]["legends"][0]["entries"]} == set(PLANNERS)


def test_class_histogram_is_stacked_by_what_the_caption_says(labels):
    text = caption("class_histogram")
    m = re.search(r"stacked by (\w+)", text)
    assert m and m[1] == "object", text
    (ax,) = labels["class_histogram.png"]["panels"]
    assert ax["bars"]["stacked"]                              # each series on those before it
    series = [s["label"] for s in ax["bars"]["series"]]
    assert series == OBJECTS                                  # one series per object
    assert ax["legend"]["title"] == m[1]
    # "the legend lists the objects from the top of the stacks down"
    assert "from the top of the stacks down" in text
    assert [e["label"] for e in ax["legend"]["entries"]] == series[::-1]
    assert "14 candidate views" in text and ax["xticks"] == [str(c) for c in range(14)]
    assert ax["xlabel"].startswith("NBV class") and ax["ylabel"] == "examples"
    # "one colour per object": 30 objects, 30 colours, the legend's the same as the bars'
    assert "one colour per object" in text
    colours = [s["color"] for s in ax["bars"]["series"]]
    assert len(set(colours)) == 30 and all(s["hatch"] == "" for s in ax["bars"]["series"])
    assert {e["label"]: e["color"] for e in ax["legend"]["entries"]} == dict(zip(series, colours))


def test_30_object_colours_are_pairwise_distinct_and_far_apart():
    assert len(PALETTE) >= 30
    cols = [object_style(k)[0] for k in range(30)]
    L = lab(cols)
    de = np.linalg.norm(L[:, None] - L[None], axis=2)[np.triu_indices(30, 1)]
    assert de.min() >= 20.0                         # CIE76 ΔE: far apart, not only unequal
    rgb = np.array([[int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)] for c in cols])
    assert np.linalg.norm(rgb[:, None] - rgb[None], axis=2)[np.triu_indices(30, 1)].min() >= 0.12
    assert L[:, 0].max() <= 88                                # none vanishes on white
    # past 30 objects the colours repeat, hatched: every style still distinct up to 120
    styles = [object_style(k) for k in range(120)]
    assert len(set(styles)) == 120 and styles[30] == (cols[0], "//")


def _voxel_colours(text: str) -> tuple[str, str]:
    m = re.search(r"occupied voxels (\w+), unknown voxels (\w+), free space not drawn", text)
    assert m, text
    return m[1], m[2]


def _legend_hues(fig: dict) -> dict[str, str]:
    (leg,) = fig["legends"]
    return {e["label"].split(" (")[0]: hue_name(e["color"]) for e in leg["entries"]}


def test_grid_figures_colours_and_titles_are_those_the_captions_name(labels):
    for cap, name in (("grids", "grids.png"), ("fig7", "fig7_grids.png")):
        occupied, unknown = _voxel_colours(caption(cap))
        hues = _legend_hues(labels[name])
        assert hues["occupied"] == occupied and hues["unknown"] == unknown, (cap, hues)
        assert "free" in hues                                # the legend says free is not drawn
    # REPORT.md's note: "blue occupied, orange unknown"
    m = re.search(r"(\w+) occupied, (\w+) unknown, free not drawn", R.FIG7_NOTE)
    hues = _legend_hues(labels["fig7_grids.png"])
    assert (hues["occupied"], hues["unknown"]) == (m[1], m[2])
    # grids: "the first example of each of up to four objects ... the object, the step and v*"
    titles = [p["title"] for p in labels["grids.png"]["panels"]]
    parsed = [re.fullmatch(r"(\S+) it(\d+) -> v\*=(\d+)", t) for t in titles]
    assert all(parsed) and [p[1] for p in parsed] == OBJECTS[:4]
    assert [int(p[3]) for p in parsed] == [2, 3, 4, 5]        # the shards' labels
    assert "up to four objects" in caption("grids")
    # Fig. 7: "each panel titled with the view chosen (its class) and the coverage reached"
    titles = [p["title"] for p in labels["fig7_grids.png"]["panels"]]
    assert titles == ["view 0 (initial): coverage 30.0%", "view 1 (class 3): coverage 50.0%",
                      "view 2 (class 5): coverage 60.0%"]
    assert "the view chosen (its class) and the coverage reached" in caption("fig7")


@pytest.mark.parametrize("text", [caption("fig5"), R.FIG5_NOTE], ids=["rst", "REPORT.md"])
def test_fig5_line_styles_and_colours_are_those_the_caption_names(labels, text):
    m = re.search(r"test set \((solid|dashed)\) and the training set \((solid|dashed)\)", text)
    assert m, text
    style = {"solid": "-", "dashed": "--"}
    (ax,) = labels["curves.png"]["panels"]
    entries = {e["label"]: e for e in ax["legend"]["entries"]}
    tests = {k[:-len(" test")]: e for k, e in entries.items() if k.endswith(" test")}
    trains = {k[:-len(" train")]: e for k, e in entries.items() if k.endswith(" train")}
    assert sorted(tests) == sorted(trains) == ["NBV-Net seed 0", "NBV-Net seed 1",
                                               "VoxNet seed 0", "VoxNet seed 1"]
    assert {e["linestyle"] for e in tests.values()} == {style[m[1]]}
    assert {e["linestyle"] for e in trains.values()} == {style[m[2]]}
    # "one colour per training": a training's two lines share one, no two trainings do
    assert "one colour per training" in text
    assert all(trains[k]["color"] == tests[k]["color"] for k in tests)
    assert len({e["color"] for e in tests.values()}) == len(tests)
    assert "top-1" in text and "top-1" in ax["ylabel"] and ax["xlabel"] == "epoch"
    if "example split" in text:
        assert "example split" in ax["title"]


def test_iterations_histogram_axes_are_what_the_caption_counts(labels):
    text = caption("iterations_histogram")
    (ax,) = labels["iterations_histogram.png"]["panels"]
    assert "views the oracle takes after the initial one" in text
    assert ax["xlabel"].startswith("next-best views per reconstruction")
    assert ax["ylabel"] == "reconstructions" and "per reconstruction" in text


def test_benchmark_figure_panels_are_those_the_caption_names(labels):
    text = caption("benchmark_figure")
    panels = {p["col"]: p for p in labels["benchmark.png"]["panels"]}
    left, right = panels[0], panels[1]
    assert re.search(r"Left: the mean over the test objects of the coverage in percent", text)
    assert left["ylabel"] == "coverage (%)" and "3 test objects" in left["title"]
    assert "95 %" in text and "95 % interval" in left["title"]
    m = re.search(r"Right: the paired difference to ``(\w+)`` in (percentage points)", text)
    assert m, text
    assert right["title"].startswith(f"paired difference to {m[1]}") and m[2] in right["ylabel"]
    assert "bootstrap 95 %" in right["title"]
    # "the horizontal line at 0 is unknown_voxels itself"
    m = re.search(r"the horizontal line at 0 is ``(\w+)`` itself", text)
    assert m
    (zero,) = [ln for ln in right["lines"] if ln["label"] == f"{m[1]} (0)"]
    assert zero["y_range"] == [0.0, 0.0]
    for p in (left, right):
        assert p["xlabel"] == "next-best views after the initial view" and "next-best views" in text


def test_no_text_of_any_figure_is_clipped_or_runs_over_another(labels):
    assert {"confusion.png", *CHECKED} <= set(labels)
    for name, fig in labels.items():
        assert fig["problems"] == [], name
    # the confusion matrix's long title, above the matrix and its colour bar
    conf = labels["confusion.png"]
    assert conf["suptitle"].replace("\n", " ") == ("nbvnet (quick preset): example-split test "
                                                   "set, epoch 11 (acc 0.462)")
    assert [p["kind"] for p in conf["panels"]] == ["2d", "colorbar"]


def test_the_check_finds_a_clipped_title_and_a_title_over_the_colour_bar():
    # the confusion matrix as it was drawn: an axes title wider than the axes, tight_layout,
    # saved without bbox_inches="tight"
    fig, ax = F.plt.subplots(figsize=(6.4, 5.6))
    im = ax.imshow(np.eye(14))
    ax.set_title("nbvnet (quick preset): example-split test set, epoch 11 (acc 0.462)")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    loose, tight = F.drawn(fig, tight=False)["problems"], F.drawn(fig, tight=True)["problems"]
    F.plt.close(fig)
    assert any(p.startswith("clipped title") for p in loose)
    assert any("overlaps a panel" in p for p in tight) and not any("clipped" in p for p in tight)


class _Cells(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.caption, self.head, self.rows, self._in = "", [], [], None

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self.rows.append([])
        if tag in ("th", "td", "caption"):
            self._in = tag
            if tag != "caption":
                self.rows[-1].append("")

    def handle_endtag(self, tag):
        self._in = None if tag in ("th", "td", "caption") else self._in

    def handle_data(self, data):
        if self._in == "caption":
            self.caption += data
        elif self._in:
            self.rows[-1][-1] += data.strip()


def test_table1_html_page_holds_the_csv_and_the_captions_columns(built):
    import csv

    page = built["table1.html"].read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>") and '<meta charset="utf-8">' in page
    cells = _Cells()
    cells.feed(page)
    with open(built["table1.csv"], newline="", encoding="utf-8") as f:
        want = list(csv.reader(f))
    assert cells.rows == want and len(want) == 5               # header + 2 objects x 2 planners
    assert cells.caption.startswith("Table 1 (") and R.TABLE1_NOTE in cells.caption
    head = want[0]
    text = caption("table1")
    # "coverage ... (mean and standard deviation ...), and the number of next-best views taken,
    # in the paper's protocol ... and after a fixed budget of views"
    assert "mean and standard deviation" in text and {"S_cov (%)", "σ_s"} <= set(head)
    assert "number of next-best views taken" in text and "I" in head
    assert "after a fixed budget of views" in text
    assert [h for h in head if h.startswith("budget@")] == ["budget@3 (%)", "budget@5 (%)",
                                                           "budget@10 (%)"]
    report_md = (built["table1.csv"].parent.parent / "REPORT.md").read_text()
    assert "`report/table1.csv|md|html`" in report_md


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_the_same_inputs_give_the_same_bytes(built, tmp_path):
    again = build(tmp_path / "again")
    for name in ("table1.html", "table1.csv", "fig6_coverage.png", "class_histogram.png",
                 "curves.png", "confusion.png", "benchmark.png"):
        assert built[name].read_bytes() == again[name].read_bytes(), name
    assert not list(itertools.chain(tmp_path.rglob(".*tmp-*")))   # no temporary file left
