"""``DIR/report.html`` of ``study all``: the verdicts first, one self-contained file.

At the top a scoreboard (counts per verdict with a colour key), a forest plot of every
numeric row (:func:`forest_figure`), then one table per kind of row (the paper's claims,
the checks that follow from the setup, the project's own results): claim, the paper's
section and number, the measured value with its interval, a verdict badge (colour and
symbol from the Okabe-Ito palette, readable without colour), n, and a thumbnail of the
supporting figure linking to it in its study's section (``id="<study>"``). Then the
studies table and every study's report, every figure inlined as base64 PNG and every link
internal (``#anchor``): the file opens offline and prints cleanly (``@media print``).
"""

from __future__ import annotations

import base64
import html
import io
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from .framework import CHECK_KIND, OWN, PAPER, Claim
from .verdicts import (
    CHECK,
    CHECK_FAILED,
    CONTRADICTED,
    MAGNITUDE_CONTRADICTED,
    NOT_RUN,
    NOT_TESTABLE,
    QUALITATIVE,
    REPRODUCED,
)


class Badge(NamedTuple):
    """How a verdict is shown: background colour, text colour, a symbol, its meaning."""

    background: str
    text: str
    symbol: str
    meaning: str


#: Verdict badges: Okabe-Ito colours (told apart under the common colour-vision
#: deficiencies), each with its own symbol so that grey print still tells them apart.
BADGES: dict[str, Badge] = {
    REPRODUCED: Badge("#009E73", "#000000", "✔", "the interval lies inside the paper's band"),
    QUALITATIVE: Badge(
        "#56B4E9", "#000000", "≈", "the paper's direction, not (shown to be) its size"
    ),
    MAGNITUDE_CONTRADICTED: Badge(
        "#E69F00", "#000000", "↕", "the paper's direction, but the interval misses its band"
    ),
    CONTRADICTED: Badge("#D55E00", "#000000", "✘", "the other side, or no practical difference"),
    NOT_TESTABLE: Badge("#F0E442", "#000000", "?", "ran, but the interval is too wide to decide"),
    CHECK: Badge("#0072B2", "#FFFFFF", "≡", "follows from the setup, and the run agrees"),
    CHECK_FAILED: Badge("#CC79A7", "#000000", "!", "follows from the setup, the run disagrees"),
    NOT_RUN: Badge(
        "#FFFFFF", "#000000", "∅", "the study did not run (or its summary is unreadable)"
    ),
}

#: The three tables: kind -> (anchor, heading, what the rows are).
TABLES = {
    PAPER: ("paper-claims", "The paper's claims", "statements of the paper, judged by a rule"),
    CHECK_KIND: (
        "checks",
        "Checks that follow from the setup",
        "true by construction (the identity in the last column): a run that agrees is a "
        "check of the code, not evidence for the paper",
    ),
    OWN: (
        "own-results",
        "The project's own results",
        "not claims of the paper: QP = closed form, latency, weak calibration",
    ),
}

STYLE = """
:root{--ink:#1a1a1a;--rule:#d0d0d0}
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",Arial,sans-serif;
color:var(--ink);max-width:76rem;margin:0 auto;padding:1rem 1.5rem;line-height:1.45}
p,li,figcaption{max-width:48rem}
h1{font-size:1.6rem}h2{font-size:1.3rem;border-bottom:1px solid var(--rule);padding-bottom:.2rem}
table{border-collapse:collapse;font-size:.88rem;margin:.5rem 0 1rem;width:100%}
td,th{border-bottom:1px solid var(--rule);padding:.3rem .45rem;vertical-align:top;text-align:left}
th{background:#f3f3f3}
td.num{white-space:nowrap;font-variant-numeric:tabular-nums}
.badge{display:inline-block;border:1px solid #000;border-radius:.8rem;padding:.05rem .5rem;
white-space:nowrap;font-size:.82rem;font-weight:600}
.board{display:flex;flex-wrap:wrap;gap:.5rem;margin:.5rem 0}
.board div{border:1px solid var(--rule);border-radius:.4rem;padding:.35rem .6rem;min-width:9rem}
.board .count{font-size:1.5rem;font-weight:700;display:block}
.key{font-size:.85rem;width:auto}.key td{border:0;padding:.15rem .4rem}
img{max-width:100%}img.thumb{width:120px;border:1px solid var(--rule)}
details summary{cursor:pointer;color:#444;font-size:.8rem}
.quick{background:#fff6d5;border:1px solid #E69F00;padding:.5rem .8rem;border-radius:.3rem}
figure{margin:1rem 0}figcaption{font-style:italic;font-size:.9rem}
nav a{margin-right:1rem}
@media print{body{max-width:none;padding:0;font-size:10pt}nav,details{display:none}
.badge,.board div{-webkit-print-color-adjust:exact;print-color-adjust:exact}
section.study{break-before:page}tr,img,figure{break-inside:avoid}h1,h2,h3{break-after:avoid}a{color:inherit;text-decoration:none}}
"""


def anchor(study: str) -> str:
    """The id of a study's section (``mono-vs-stereo``)."""
    return re.sub(r"[^a-z0-9-]+", "-", study.lower())


def figure_anchor(study: str, name: str) -> str:
    """The id of one figure in a study's section."""
    return f"{anchor(study)}--{anchor(Path(name).stem.replace('_', '-'))}"


def badge(verdict: str, quick: bool = False) -> str:
    """The verdict as an HTML badge (``data-verdict`` names it for tests and styles)."""
    b = BADGES.get(verdict, BADGES[NOT_TESTABLE])
    q = " (quick)" if quick else ""
    return (
        f'<span class="badge" data-verdict="{html.escape(verdict)}" '
        f'style="background:{b.background};color:{b.text}" title="{html.escape(b.meaning)}">'
        f"{b.symbol} {html.escape(verdict)}{q}</span>"
    )


def counts(claims: Sequence[tuple[str, Claim]]) -> dict[str, int]:
    """Rows per verdict, in :data:`BADGES` order (zero counts kept)."""
    out = dict.fromkeys(BADGES, 0)
    for _, c in claims:
        out[c.verdict if c.verdict in out else NOT_TESTABLE] += 1
    return out


def _png(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def thumbnail(path: Path, width: int = 200) -> bytes | None:
    """A small palette PNG of a figure (None: missing or unreadable)."""
    try:
        from PIL import Image

        with Image.open(path) as src:
            im = src.convert("RGB")
        h = max(1, round(im.height * width / im.width))
        small = im.resize((width, h), Image.Resampling.LANCZOS).quantize(64)
        buf = io.BytesIO()
        small.save(buf, "PNG", optimize=True)
        return buf.getvalue()
    except (OSError, ValueError):
        return None


def compact_png(data: bytes) -> bytes:
    """A figure re-encoded as a 256-colour palette PNG when that is smaller (matplotlib
    plots have few colours: about a third of the size), else unchanged."""
    try:
        from PIL import Image

        with Image.open(io.BytesIO(data)) as src:
            im = src.convert("RGB")
        buf = io.BytesIO()
        im.quantize(256).save(buf, "PNG", optimize=True)
    except (OSError, ValueError):
        return data
    return buf.getvalue() if buf.tell() < len(data) else data


def forest_figure(claims: Sequence[tuple[str, Claim]]) -> tuple[bytes, int] | None:
    """Every numeric row as one picture: its 95 % interval (coloured by verdict), the value
    it was judged against (a black diamond) and its band (grey). Ratios and other positive
    quantities on a log axis; differences in units of their practical margin (band ±1).

    Returns:
        The PNG and the number of rows drawn, or None when no row is numeric.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.artist import Artist
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    ratio: list[tuple[str, Claim]] = []
    diff: list[tuple[str, Claim]] = []
    for st, c in claims:
        if not c.numeric or c.reference is None:
            continue
        assert c.low is not None and c.high is not None
        if c.reference > 0 and c.low > 0:
            ratio.append((st, c))
        else:
            half = (
                (c.band_high - c.band_low) / 2
                if c.band_low is not None and c.band_high is not None
                else abs(c.reference)
            )
            if half > 0:
                diff.append((st, c))
    panels = [(p, name) for p, name in ((ratio, "ratio"), (diff, "diff")) if p]
    if not panels:
        return None
    heights = [len(p) + 1.5 for p, _ in panels]
    fig, axes = plt.subplots(
        len(panels),
        1,
        figsize=(13, 0.3 * sum(heights) + 1.8),
        gridspec_kw={"height_ratios": heights},
        squeeze=False,
    )
    for ax, (rows, name) in zip(axes[:, 0], panels, strict=True):
        labels = []
        for i, (st, c) in enumerate(rows):
            y = len(rows) - 1 - i
            assert c.value is not None and c.low is not None and c.high is not None
            assert c.reference is not None
            k = 1.0
            if name == "diff":
                k = (
                    (c.band_high - c.band_low) / 2
                    if c.band_low is not None and c.band_high is not None
                    else abs(c.reference)
                )
            if c.band_low is not None and c.band_high is not None:
                lo, hi = c.band_low / k, c.band_high / k
                if name == "ratio":
                    lo = max(lo, c.reference / CLIP)
                ax.fill_betweenx([y - 0.35, y + 0.35], lo, hi, color="0.85", lw=0)
            b = BADGES.get(c.verdict, BADGES[NOT_TESTABLE])
            lo, hi = c.low / k, c.high / k
            if name == "ratio":  # an interval reaching 1e294 is drawn to 1e3 x the reference
                lo, hi = max(lo, c.reference / CLIP), min(hi, c.reference * CLIP)
            else:
                lo, hi = max(lo, -CLIP), min(hi, CLIP)
            ax.plot([lo, hi], [y, y], color=b.background, lw=3.5, zorder=2)
            ax.plot([lo, hi], [y, y], color="black", lw=0.6, zorder=2)
            v = min(max(c.value / k, lo), hi)
            ax.plot(v, y, "o", color=b.background, mec="black", ms=6, zorder=3)
            ax.plot(c.reference / k, y, "D", color="black", ms=4, zorder=4)
            text = c.claim if len(c.claim) <= 80 else c.claim[:77] + "..."
            labels.append(f"{st}: {text}")
        ax.set_yticks(range(len(rows) - 1, -1, -1), labels, fontsize=8)
        ax.set_ylim(-0.8, len(rows) - 0.2)
        ax.grid(axis="x", color="0.9")
        if name == "ratio":
            ax.set_xscale("log")
            ax.set_xlabel("measured value and 95 % interval (log axis: ratios, shapes)")
            ax.set_title("Ratios and positive quantities", fontsize=10, loc="left")
        else:  # linear within ±1 margin, logarithmic beyond: outliers do not hide the band
            ax.set_xscale("symlog", linthresh=1.0)
            for x in (-1, 0, 1):
                ax.axvline(x, color="0.5", lw=0.7, ls=":" if x else "-")
            ax.set_xlabel("difference / its practical margin (band: ±1 margin; log beyond ±1)")
            ax.set_title("Differences, in units of their margin", fontsize=10, loc="left")
    used = list(dict.fromkeys(c.verdict for _, c in ratio + diff))
    handles: list[Artist] = [
        Line2D([], [], color=BADGES[v].background, lw=4, label=f"{BADGES[v].symbol} {v}")
        for v in BADGES
        if v in used
    ]
    handles += [
        Line2D([], [], marker="D", color="black", ls="", label="value judged against"),
        Patch(color="0.85", label="the claim's band"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Every numeric row: the measured interval against the value it was judged by")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return compact_png(buf.getvalue()), len(ratio) + len(diff)


#: Forest plot: intervals are drawn to at most this factor (ratios) or this many margins
#: (differences) from the reference; the table gives the full interval.
CLIP = 1e3

_IMG = re.compile(
    r'<p>\s*<img alt="([^"]*)" src="([^"]+)"\s*/?>\s*</p>|<img alt="([^"]*)" src="([^"]+)"\s*/?>'
)
_HREF = re.compile(r'href="([^"#][^"]*)"')


def _study_body(study: str, body: str, folder: Path) -> str:
    """A study's report as HTML: figures inlined with ids, links made internal."""

    def img(m: re.Match[str]) -> str:
        alt, src = (m.group(1), m.group(2)) if m.group(2) else (m.group(3), m.group(4))
        p = folder / html.unescape(src)
        if not p.is_file():
            return f'<p class="missing">figure {html.escape(src)} missing</p>'
        data = _png(compact_png(p.read_bytes()))
        return f'<figure id="{figure_anchor(study, src)}"><img alt="{alt}" src="{data}"/></figure>'

    body = _IMG.sub(img, body)
    return _HREF.sub(lambda m: f'href="#{anchor(study)}"', body)


def _cell(c: Claim, study: str, folder: Path, thumbs: dict[Path, str | None]) -> str:
    if not c.figure:
        return "-"
    p = folder / c.figure
    if p not in thumbs:
        t = thumbnail(p) if p.is_file() else None
        thumbs[p] = None if t is None else _png(t)
    src = thumbs[p]
    if src is None:
        return "-"
    return (
        f'<a href="#{figure_anchor(study, c.figure)}"><img class="thumb" '
        f'alt="{html.escape(c.figure)}" src="{src}"/></a>'
    )


def claims_table(
    kind: str, rows: Sequence[tuple[str, Claim]], out: Path, thumbs: dict[Path, str | None]
) -> str:
    """One kind's table as HTML."""
    ident, title, what = TABLES[kind]
    head = ["study", "claim", "section", "paper's number", "measured [95 % CI]", "verdict", "n"]
    head += ["identity"] if kind == CHECK_KIND else []
    head += ["figure"]
    cells = []
    for study, c in rows:
        folder = out / study.replace("-", "_")
        claim = html.escape(c.claim) + (
            f"<details><summary>evidence</summary>{html.escape(c.evidence)}</details>"
        )
        r = [
            f'<a href="#{anchor(study)}">{html.escape(study)}</a>',
            claim,
            html.escape(c.section or "-"),
            html.escape(c.paper or "-"),
            f'<span class="num">{html.escape(c.measured_text())}</span>',
            badge(c.verdict, c.quick),
            "-" if c.n is None else str(c.n),
        ]
        r += [html.escape(c.why or "-")] if kind == CHECK_KIND else []
        r += [_cell(c, study, folder, thumbs)]
        cells.append("<tr>" + "".join(f"<td>{x}</td>" for x in r) + "</tr>")
    body = "".join(cells) or f'<tr><td colspan="{len(head)}">none</td></tr>'
    return (
        f'<section id="{ident}"><h2>{html.escape(title)} ({len(rows)})</h2>'
        f"<p>{html.escape(what)}.</p><table><thead><tr>"
        + "".join(f"<th>{h}</th>" for h in head)
        + f"</tr></thead><tbody>{body}</tbody></table></section>"
    )


def scoreboard(claims: Sequence[tuple[str, Claim]]) -> str:
    """Counts per verdict (``data-verdict``/``data-count``) and the colour key."""
    n = counts(claims)
    boxes = "".join(
        f'<div data-verdict="{html.escape(v)}" data-count="{k}">{badge(v)}'
        f'<span class="count">{k}</span></div>'
        for v, k in n.items()
    )
    key = "".join(
        f"<tr><td>{badge(v)}</td><td>{html.escape(b.meaning)}</td></tr>" for v, b in BADGES.items()
    )
    return (
        f'<section id="scoreboard"><h2>Scoreboard: {len(claims)} rows</h2>'
        f'<div class="board">{boxes}</div>'
        f'<table class="key"><tbody>{key}</tbody></table></section>'
    )


def write_html(
    out: Path,
    summaries: dict[str, dict[str, Any]],
    claims: Sequence[tuple[str, Claim]],
    studies_rows: Sequence[tuple[str, str, str]],
    *,
    title: str,
    preamble: Sequence[str] = (),
    rules: str = "",
    quick: bool = False,
) -> Path:
    """Write ``out/report.html``.

    Args:
        out: The suite's folder.
        summaries: The readable summaries, by study.
        claims: Every row, with its study.
        studies_rows: (study, headline, time) per study, for the studies table.
        title: The page's first heading.
        preamble: Paragraphs (plain text) under it.
        rules: How the verdicts are reached.
        quick: A ``--quick`` run (a banner says so).

    Returns:
        The path written.
    """
    import markdown

    thumbs: dict[Path, str | None] = {}
    md = markdown.Markdown(extensions=["tables"])
    parts = [f"<h1>{html.escape(title)}</h1>"]
    nav = [("scoreboard", "Scoreboard"), ("forest", "Forest plot")]
    nav += [(TABLES[k][0], TABLES[k][1]) for k in TABLES] + [("studies", "Studies")]
    parts.append(
        "<nav>" + "".join(f'<a href="#{i}">{html.escape(t)}</a>' for i, t in nav) + "</nav>"
    )
    if quick:
        parts.append(
            '<p class="quick"><b>Quick run</b> (<code>study all --quick</code>): small sizes. '
            "Every verdict is marked (quick) with its n; below 20 units the rules say "
            "&ldquo;n too small&rdquo; (not testable). Run without <code>--quick</code> for "
            "the full sizes.</p>"
        )
    parts += [f"<p>{html.escape(p)}</p>" for p in preamble if p]
    parts.append(scoreboard(claims))
    forest = forest_figure(claims)
    if forest is None:
        parts.append('<section id="forest"><h2>Forest plot</h2><p>No numeric row.</p></section>')
    else:
        png, k = forest
        parts.append(
            '<section id="forest"><h2>Forest plot</h2><figure>'
            f'<img alt="forest plot of {k} numeric rows" src="{_png(png)}"/>'
            f"<figcaption>{k} of {len(claims)} rows have a measured interval. Look at where "
            "each coloured bar (the 95 % interval, coloured by verdict) lies against the "
            "grey band: inside it is reproduced, beside it on the paper's side magnitude "
            "contradicted; the black diamond is the value it was judged against.</figcaption>"
            "</figure></section>"
        )
    for kind in TABLES:
        rows = [(s, c) for s, c in claims if c.kind == kind]
        parts.append(claims_table(kind, rows, out, thumbs))
    if rules:
        parts.append(f"<p>{html.escape(rules).replace('*', '')}</p>")
    st_rows = "".join(
        f'<tr><td><a href="#{anchor(n)}">{html.escape(n)}</a></td><td>{html.escape(h)}</td>'
        f'<td class="num">{html.escape(t)}</td></tr>'
        for n, h, t in studies_rows
    )
    parts.append(
        '<section id="studies"><h2>Studies</h2><table><thead><tr><th>study</th>'
        "<th>headline</th><th>time [s]</th></tr></thead>"
        f"<tbody>{st_rows}</tbody></table></section>"
    )
    for n in summaries:
        folder = out / n.replace("-", "_")
        md.reset()
        try:
            body = md.convert((folder / "report.md").read_text())
        except OSError as e:
            body = f"<p>report.md unreadable: {html.escape(str(e))}</p>"
        parts.append(
            f'<section class="study" id="{anchor(n)}">{_study_body(n, body, folder)}</section>'
        )
    for n in dict.fromkeys(st for st, c in claims if st not in summaries):
        why = "; ".join(c.evidence for st, c in claims if st == n and c.verdict == NOT_RUN)
        parts.append(
            f'<section class="study" id="{anchor(n)}"><h1>{html.escape(n)}</h1>'
            f"<p>{badge(NOT_RUN)} {html.escape(why or 'not run')}</p></section>"
        )
    doc = (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width,initial-scale=1">'
        f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>"
        + "\n".join(parts)
        + "</body></html>\n"
    )
    path = out / "report.html"
    path.write_text(doc)
    return path
