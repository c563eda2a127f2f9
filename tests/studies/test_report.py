"""``study all``'s index and report: kinds apart, the scoreboard, badges, the forest plot,
internal links only, unreadable summaries named (no traceback), and a real browser.

The browser test opens the report in headless Chromium (skipped without it unless
CONSTRAINED_SERVO_REQUIRE_BROWSER is set, as in CI) and checks what a reader sees.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib import pyplot as plt

from constrained_servo.studies import run_study
from constrained_servo.studies import verdicts as vd
from constrained_servo.studies.framework import CHECK_KIND, OWN, PAPER, Claim
from constrained_servo.studies.results_html import BADGES, anchor, forest_figure
from constrained_servo.studies.stats import Interval
from constrained_servo.studies.suite import (
    collect_claims,
    load_summaries,
    verdict_counts,
    write_html,
    write_index,
)


def _figure(path: Path) -> None:
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1], [0, 1])
    ax.set_title("a figure")
    fig.savefig(path, dpi=60)
    plt.close(fig)


def _claims() -> list[dict]:
    """One row of each kind and several verdicts, built by the real rules."""
    ratio = vd.value_verdict(Interval(2.4, 2.0, 2.8), 2.3, vd.relative_band(2.3, 0.25), null=1.0)
    far = vd.value_verdict(Interval(6.0, 5.0, 7.5), 2.3, vd.relative_band(2.3, 0.25), null=1.0)
    wide = vd.value_verdict(Interval(2.0, 0.5, 9.0), 2.3, vd.relative_band(2.3, 0.25), null=1.0)
    eq = vd.equality_verdict(np.full(30, 1e-6) + np.linspace(-1e-6, 1e-6, 30), 1e-4)
    eff = vd.effect_verdict(np.linspace(-1e-6, 1e-6, 30), 1e-4, -1, "gain")
    own = vd.value_verdict(Interval(1.0, 0.95, 1.04), 1.0, vd.Band(0.9, 1.1))
    rows = [
        Claim.ruled("ratio 2.3", ratio, section="5.2.3", paper="2.30", figure="fig.png"),
        Claim.ruled("right / stereo", far, section="5.2.3", paper="3.02", figure="fig.png"),
        Claim.ruled("too wide", wide, section="5.2.3", paper="2.30"),
        Claim.ruled("c = s", eq, kind=CHECK_KIND, why="G J = 0", figure="nope.png"),
        Claim.ruled(
            "correction helps", eff, kind=CHECK_KIND, holds=(vd.CONTRADICTED,), why="J^T G^T = 0"
        ),
        Claim.ruled("latency gain", own, kind=OWN, figure="fig.png"),
    ]
    return [c._asdict() for c in rows]


@pytest.fixture
def results(tmp_path: Path) -> Path:
    """A suite folder: one good study, one with a corrupt summary, one without any."""
    good = tmp_path / "mono_vs_stereo"
    good.mkdir()
    _figure(good / "fig.png")
    (good / "report.md").write_text(
        "# Mono\n\n![what to look at](fig.png)\n\n*what to look at*\n\n[raw](summary.json)\n"
    )
    (good / "summary.json").write_text(json.dumps({"study": "mono-vs-stereo", "claims": _claims()}))
    bad = tmp_path / "smoothness"
    bad.mkdir()
    (bad / "summary.json").write_text('{"study": "smoothness", "claims": [')
    (tmp_path / "latency").mkdir()
    return tmp_path


def _build(out: Path, quick: bool = False) -> tuple[str, str, list[tuple[str, Claim]]]:
    summaries, unreadable = load_summaries(out, ["mono-vs-stereo", "smoothness", "latency"])
    claims = collect_claims(summaries, unreadable)
    index = write_index(out, summaries, claims, {"mono-vs-stereo": 3.0}, 3.0, quick=quick)
    page = write_html(out, summaries, claims, {"mono-vs-stereo": 3.0}, quick=quick)
    return index.read_text(), page.read_text(), claims


def test_the_rules_fill_the_rows_and_checks_never_read_as_findings(results):
    _, _, claims = _build(results)
    by = {c.claim: c for _, c in claims}
    assert by["ratio 2.3"].verdict == vd.REPRODUCED and by["ratio 2.3"].kind == PAPER
    assert (by["ratio 2.3"].low, by["ratio 2.3"].high, by["ratio 2.3"].reference) == (2.0, 2.8, 2.3)
    assert by["right / stereo"].verdict == vd.MAGNITUDE_CONTRADICTED
    assert by["too wide"].verdict == vd.NOT_TESTABLE
    # a check shows "check", never "reproduced" / "contradicted"
    assert by["c = s"].verdict == vd.CHECK and by["correction helps"].verdict == vd.CHECK
    assert by["latency gain"].kind == OWN and by["latency gain"].verdict == vd.REPRODUCED
    failed = Claim.ruled("x", by_ruling_contradicted(), kind=CHECK_KIND)
    assert failed.verdict == vd.CHECK_FAILED


def by_ruling_contradicted() -> vd.Ruling:
    return vd.value_verdict(Interval(0.5, 0.4, 0.6), 2.3, vd.relative_band(2.3, 0.25), null=1.0)


def test_unreadable_summaries_are_named_not_run_with_the_reason(results):
    index, page, claims = _build(results)
    states = {n: c for n, c in claims if c.verdict == vd.NOT_RUN}
    assert "corrupt summary.json" in states["smoothness"].evidence
    assert "no summary.json" in states["latency"].evidence
    assert "not run (unreadable: corrupt summary.json" in index
    assert "not run (unreadable: no summary.json in latency/)" in page
    # "not run" is its own state, apart from "not testable"
    n = verdict_counts(claims)
    assert n[vd.NOT_RUN] == 3 and n[vd.NOT_TESTABLE] == 1  # smoothness, latency, images


def test_the_cli_rebuilds_the_report_from_a_folder_with_a_corrupt_summary(results, capsys):
    assert run_study("all", ["--report-only", "--out", str(results)]) == 0
    page = (results / "report.html").read_text()
    assert "corrupt summary.json" in page and "Traceback" not in capsys.readouterr().err


def test_index_has_a_scoreboard_and_three_tables_in_order(results):
    index, _, claims = _build(results)
    heads = [ln for ln in index.splitlines() if ln.startswith("## ")]
    assert heads[:4] == [
        "## Scoreboard",
        "## The paper's claims",
        "## Checks that follow from the setup",
        "## The project's own results",
    ]
    board = dict(re.findall(r"^\| ([a-z ]+) \| (\d+) \|$", index, re.MULTILINE))
    assert {k: int(v) for k, v in board.items()} == verdict_counts(claims)
    checks = index.split("## Checks")[1].split("## The project's")[0]
    assert "G J = 0" in checks and "| check |" in checks and "reproduced" not in checks
    paper = index.split("## The paper's claims")[1].split("## Checks")[0]
    assert "| 2.30 |" in paper and "2.4 [2, 2.8]" in paper


def test_quick_rows_are_marked_and_small_n_is_n_too_small(results):
    summary = json.loads((results / "mono_vs_stereo" / "summary.json").read_text())
    for i, c in enumerate(summary["claims"]):
        c["n"] = 30 if i == 0 else 5
    summary["quick"] = True
    (results / "mono_vs_stereo" / "summary.json").write_text(json.dumps(summary))
    index, page, claims = _build(results, quick=True)
    rows = {c.claim: c for n, c in claims if n == "mono-vs-stereo"}
    assert rows["ratio 2.3"].verdict == vd.REPRODUCED and rows["ratio 2.3"].quick
    assert rows["right / stereo"].verdict == vd.NOT_TESTABLE
    assert "n too small" in rows["right / stereo"].evidence
    assert "| reproduced (quick) | 30 |" in index and "Quick run" in index.splitlines()[2]
    assert "reproduced (quick)" in page


def test_the_html_is_self_contained_with_internal_links_and_badges(results):
    _, page, claims = _build(results)
    ids = set(re.findall(r'id="([^"]+)"', page))
    hrefs = re.findall(r'href="([^"]*)"', page)
    assert hrefs and all(h.startswith("#") and h[1:] in ids for h in hrefs), [
        h for h in hrefs if not h.startswith("#") or h[1:] not in ids
    ]
    assert anchor("mono-vs-stereo") in ids and "mono-vs-stereo--fig" in ids
    srcs = re.findall(r'<img[^>]* src="([^"]+)"', page)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    for v, b in BADGES.items():
        if verdict_counts(claims)[v]:
            assert f'data-verdict="{v}" style="background:{b.background}' in page
    assert "@media print" in page and "sans-serif" in page
    assert len(page.encode()) < 5e6


def test_the_forest_plot_draws_every_numeric_row():
    rows = [("s", Claim.from_json(c)) for c in _claims()]
    png, k = forest_figure(rows)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert k == sum(c.numeric and c.reference is not None for _, c in rows) == 6
    assert forest_figure([("s", Claim("x", vd.NOT_RUN, "e"))]) is None


def test_badges_are_distinct_in_colour_and_symbol():
    assert len({b.background for b in BADGES.values()}) == len(BADGES)
    assert len({b.symbol for b in BADGES.values()}) == len(BADGES)
    assert set(BADGES) == set(vd.STATES)


# --- a real browser -------------------------------------------------------------------

PROBE = """<script>
window.addEventListener('load', () => {
  const t0 = performance.now();
  const ids = new Set([...document.querySelectorAll('[id]')].map(e => e.id));
  const out = {
    badges: [...document.querySelectorAll('.badge')].map(
      b => [b.dataset.verdict, getComputedStyle(b).backgroundColor]),
    board: [...document.querySelectorAll('#scoreboard .board div')].map(
      d => [d.dataset.verdict, +d.querySelector('.count').textContent]),
    dead: [...document.querySelectorAll('a[href]')].map(a => a.getAttribute('href'))
      .filter(h => !h.startsWith('#') || !ids.has(h.slice(1))),
    links: document.querySelectorAll('a[href]').length,
    broken: [...document.images].filter(i => !i.complete || i.naturalWidth === 0).map(i => i.alt),
    images: document.images.length,
    font: getComputedStyle(document.body).fontFamily,
    load_ms: performance.timing.loadEventStart - performance.timing.navigationStart,
  };
  const pre = document.createElement('pre');
  pre.id = 'probe';
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>"""


def _rgb(hex_colour: str) -> str:
    h = hex_colour.lstrip("#")
    return "rgb({}, {}, {})".format(*(int(h[i : i + 2], 16) for i in (0, 2, 4)))


@pytest.fixture(scope="module")
def chromium() -> str:
    from constrained_servo.viz import find_chromium

    exe = find_chromium()
    if exe is None:
        msg = "headless Chromium not found: install it with 'sudo apt-get install -y chromium'"
        if os.environ.get("CONSTRAINED_SERVO_REQUIRE_BROWSER"):
            pytest.fail(msg + " (required: CONSTRAINED_SERVO_REQUIRE_BROWSER is set)")
        pytest.skip(msg)
    return exe


def test_a_real_browser_shows_the_badges_counts_links_and_images(results, chromium):
    from constrained_servo.viz.browser import page_dom

    index, page, claims = _build(results)
    probe_page = results / "probe.html"
    probe_page.write_text(page.replace("</body>", PROBE + "</body>"))
    dom = page_dom(probe_page, at=None, settle_ms=3000)
    m = re.search(r'<pre id="probe">(.*?)</pre>', dom, re.DOTALL)
    assert m, dom[-2000:]
    got = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    # every badge has its verdict's colour
    assert got["badges"] and all(_rgb(BADGES[v].background) == c for v, c in got["badges"])
    # the scoreboard's counts are index.md's
    board = {k: int(v) for k, v in re.findall(r"^\| ([a-z ]+) \| (\d+) \|$", index, re.M)}
    assert dict(got["board"]) == board == verdict_counts(claims)
    assert got["links"] > 5 and got["dead"] == []
    assert got["images"] >= 3 and got["broken"] == []
    assert "serif" in got["font"] and not got["font"].startswith("serif")
    assert 0 <= got["load_ms"] < 2000


# --- figures: units for reading, overlaid curves told apart, titles, legends -----------


def test_figure_6_is_in_mm_and_mm2_without_tiny_ticks():
    from constrained_servo.studies import figures
    from constrained_servo.studies.fitting import fit_error_distributions

    rng = np.random.default_rng(3)
    x = np.linalg.norm(rng.normal(0, 3e-3, (80, 3)), axis=1)  # metres, a few mm
    fig = figures.error_histograms({"stereo": x}, {"stereo": fit_error_distributions(x)}, "t")
    fig.canvas.draw()
    top, bottom = fig.axes[0], fig.axes[1]
    assert top.get_xlabel() == "3-D error |e| [mm]" and "[mm^2]" in bottom.get_xlabel()
    assert top.get_xlim()[1] > 1.0  # mm, not 0.00x m
    ticks = [t.get_text() for t in bottom.get_xticklabels()]
    assert ticks and all(len(t) <= 6 for t in ticks), ticks  # no "0.00000025"
    plt.close(fig)


def test_figure_9_tells_the_overlaid_curves_apart():
    from constrained_servo.studies import figures

    a = np.linspace(1e-3, 2e-3, 10)
    fig = figures.per_position(
        {"stacked": a, "constrained": a + 1e-9},
        "3-D error [mm]",
        "t",
        ("constrained", "stacked"),
        scale=1e3,
        diff_unit="mm",
    )
    left, right = fig.axes
    st, co = left.get_lines()
    assert st.get_linestyle() != co.get_linestyle() and co.get_markerfacecolor() == "none"
    assert [t.get_text() for t in left.get_legend().get_texts()] == ["stacked", "constrained"]
    assert right.get_legend() is not None and "[mm]" in right.get_ylabel()
    assert np.allclose(right.get_lines()[-1].get_ydata(), 1e-6)  # mm
    plt.close(fig)


def test_the_demo_plots_have_titles_and_frames(tmp_path):
    from constrained_servo.loops.simulation import Trace
    from constrained_servo.viz import plots

    n = 5
    tr = Trace(
        "r",
        "stereo",
        0.1,
        1.0,
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.ones((n, 6)),
        np.ones((n, 8)),
        np.ones(8),
        np.ones((n, 3)),
        np.ones(3),
        np.ones((n, 4, 3)),
        np.ones((4, 3)),
        np.zeros(2),
        np.ones(2),
    )
    seen = {}
    orig = plots._save

    def spy(fig, path):
        seen[path.name] = fig._suptitle.get_text() if fig._suptitle else ""
        return orig(fig, path)

    plots._save = spy
    try:
        plots.plot_screws({"stereo": tr}, tmp_path / "screws.png")
        plots.plot_errors({"stereo": tr}, tmp_path / "errors.png")
        plots.plot_tool_paths({"stereo": tr}, tmp_path / "tool_paths.png")
    finally:
        plots._save = orig
    assert "LOCAL_WORLD_ALIGNED at the tool origin" in seen["screws.png"]
    assert "world frame" in seen["tool_paths.png"] and "world frame" in seen["errors.png"]


def test_rendered_frames_carry_a_legend():
    from constrained_servo.vision.overlay import annotate_frame

    img = np.full((240, 320, 3), 90, np.uint8)
    F = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    goal = np.array([200, 200, 190, 200, 250, 220, 240, 220.0])
    plain = annotate_frame(img, "left", F, goal, legend=False)
    marked = annotate_frame(img, "left", F, goal, legend=True)  # as write_frames draws them
    box = marked[2:40, 2:120].astype(int)
    assert (plain[2:40, 2:120] == 90).all() and box.mean() > 150  # a light box with text
    assert (box < 60).any()  # dark text on it
    assert (marked[150:, 150:] == plain[150:, 150:]).all()  # the rest of the frame untouched
