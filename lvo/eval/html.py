"""``report.html``: the run report as one self-contained page, verdict first.

The page needs nothing but itself: images are embedded as base64 PNG (``data:`` URIs), the style
is inline, there is no script, and a Content-Security-Policy (``default-src 'none'; img-src data:;
style-src 'unsafe-inline'``) tells the browser to fetch nothing else, so it opens the same from a
mail attachment, an archive or a machine without network.

Per sequence, in order: the verdict (:func:`lvo.eval.report.verdict`: optimized against the raw
network and every other estimate, the better value marked), the top view and the error over
distance, the predicted depth strip and the features, every trajectory figure and the run
statistics with their meanings (both folded away in ``<details>``).  With several sequences or
runs the table across them (:func:`lvo.eval.report.across_table`) comes first.

:func:`render_report_html` takes what :func:`lvo.eval.report.render_report_md` takes, so the
Markdown and the HTML report show the same things in the same order.
"""

from __future__ import annotations

import base64
import html
import logging
import re
from pathlib import Path

from ..fileio import atomic_write_text
from . import report as rep

logger = logging.getLogger(__name__)

__all__ = ["render_report_html", "write_report_html", "CSP"]

#: the page's Content-Security-Policy: nothing is fetched, images only from data: URIs
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"

_STYLE = """
:root { color-scheme: light; }
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif;
       margin: 0 auto; max-width: 1760px; padding: 24px 28px 60px; color: #1d232b; background: #fff; }
h1 { font-size: 26px; margin: 0 0 4px; }
h2 { font-size: 21px; margin: 36px 0 6px; padding-top: 12px; border-top: 2px solid #e3e7ec; }
h3 { font-size: 16px; margin: 22px 0 8px; color: #34404d; }
.sub { color: #5b6774; margin: 0 0 14px; }
.sentence { font-size: 16px; margin: 8px 0 10px; }
table { border-collapse: collapse; margin: 6px 0 6px; font-variant-numeric: tabular-nums; }
th, td { padding: 5px 11px; border-bottom: 1px solid #e3e7ec; text-align: right; white-space: nowrap; }
th { background: #f3f5f8; font-weight: 600; }
th:first-child, td:first-child, table.across td:nth-child(2), table.across th:nth-child(2) { text-align: left; }
.scroll { overflow-x: auto; max-width: 100%; }
td.best { font-weight: 700; background: #dff3e4; color: #0d5b25; }
td.best::after { content: " \\2713"; }
table.stats td { white-space: normal; text-align: left; }
table.stats td.meaning { color: #5b6774; }
.note { color: #5b6774; font-size: 13px; margin: 2px 0 10px; }
.plots { display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }
figure { margin: 0 0 12px; }
figure img { max-width: 100%; height: auto; border: 1px solid #e3e7ec; }
.plots figure { flex: 0 1 auto; }  /* natural size: side by side where the window is wide */
figcaption { color: #5b6774; font-size: 13px; margin-top: 3px; }
details { margin: 12px 0; border: 1px solid #e3e7ec; border-radius: 4px; padding: 6px 12px; }
summary { cursor: pointer; font-weight: 600; color: #34404d; }
a { color: #1a5fb4; }
"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _slug(text: str | None) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", str(text)) if text is not None else "run"


def data_uri(png: bytes) -> str:
    """``data:image/png;base64,...`` of PNG bytes."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _verdict_html(v: rep.Verdict, slug: str) -> list[str]:
    out = [
        f'<p class="sentence">{_e(v.sentence)}</p>',
        f'<div class="scroll"><table class="verdict" id="verdict-{slug}"><thead><tr><th>estimate</th>'
        + "".join(f"<th>{_e(c[1])}</th>" for c in v.columns)
        + "</tr></thead><tbody>",
    ]
    for r in v.rows:
        cells = "".join(
            f'<td class="best" title="the better value">{_e(v.cell(r, c[0]))}</td>'
            if c[0] in r.best
            else f"<td>{_e(v.cell(r, c[0]))}</td>"
            for c in v.columns
        )
        out.append(f'<tr data-estimate="{_e(r.name)}"><td>{_e(r.label)}</td>{cells}</tr>')
    out.append("</tbody></table></div>")
    out.append(
        '<p class="note">Marked: the better value of a column (lower; frames/s higher). '
        "frames/s and frames lost are the run's, on the trajectory it made."
        + "".join(f" {_e(n[0].upper() + n[1:])}." for n in v.notes)
        + "</p>"
    )
    return out


def _across_html(rows: list) -> list[str]:
    labels, table = rep.across_table(rows)
    several = any(n > 1 for _, _, n, _, _ in table)
    out = [
        '<div class="scroll"><table class="across" id="across"><thead><tr><th>sequence</th><th>estimate</th>'
        + ("<th>runs</th>" if several else "")
        + "".join(f"<th>{_e(c)}</th>" for c in labels)
        + "</tr></thead><tbody>"
    ]
    for seq, label, n, cells, flags in table:
        tds = "".join(f'<td class="best">{_e(c)}</td>' if b else f"<td>{_e(c)}</td>" for c, b in zip(cells, flags))
        out.append(f"<tr><td>{_e(seq)}</td><td>{_e(label)}</td>" + (f"<td>{n}</td>" if several else "") + tds + "</tr>")
    out.append("</tbody></table></div>")
    out.append(
        '<p class="note">'
        + ("Cells: mean ± std (max) over the runs (population std). " if several else "")
        + "Marked: the better value within a sequence.</p>"
    )
    return out


def _figure_table_html(figs: dict) -> list[str]:
    """The Markdown figure table (every figure, one column per estimate) as HTML."""
    lines = rep._figure_rows(figs)
    out = []
    rows = [ln for ln in lines if ln.startswith("|")]
    for ln in lines:
        if not ln.startswith("|") and ln.strip():
            out.append(f'<p class="note">{_e(ln.strip("_"))}</p>')
    if rows:
        head = [c.strip() for c in rows[0].strip("|").split("|")]
        out.append(
            '<table class="figures"><thead><tr>' + "".join(f"<th>{_e(c)}</th>" for c in head) + "</tr></thead><tbody>"
        )
        for ln in rows[2:]:
            out.append("<tr>" + "".join(f"<td>{_e(c.strip())}</td>" for c in ln.strip("|").split("|")) + "</tr>")
        out.append("</tbody></table>")
    return out


def _stats_html(info: dict, slug: str) -> list[str]:
    out = [
        f'<table class="stats" id="stats-{slug}"><thead><tr><th>statistic</th><th>value</th><th>meaning</th>'
        "</tr></thead><tbody>"
    ]
    for key, label, value, meaning in rep.stat_rows(info):
        out.append(
            f'<tr data-key="{_e(key)}"><td>{_e(label)}</td><td>{_e(value)}</td>'
            f'<td class="meaning">{_e(meaning)}</td></tr>'
        )
    out.append("</tbody></table>")
    return out


def _image_html(img: rep.ReportImage, slug: str) -> str:
    ident = f"{img.kind.replace('_', '-')}-{slug}"
    if img.png is None:
        return (
            f'<figure id="{ident}" class="{_e(img.kind)} missing"><figcaption>{_e(img.caption)} '
            "(image not available)</figcaption></figure>"
        )
    return (
        f'<figure id="{ident}" class="{_e(img.kind)}"><img src="{data_uri(img.png)}" alt="{_e(img.caption)}">'
        f"<figcaption>{_e(img.caption)}</figcaption></figure>"
    )


def _links_html(links: list[tuple[str, str]]) -> list[str]:
    if not links:
        return []
    items = [f'<li><a href="{_e(href)}">{_e(text)}</a></li>' for text, href in links]
    return ['<ul class="links">', *items, "</ul>"]


def _subtitle(info: dict) -> str:
    bits = []
    for key, fmt in (
        ("mode", "mode {}"),
        ("frames", "{} frames"),
        ("keyframes", "{} keyframes"),
        ("depth_source", "depth: {}"),
    ):
        if info.get(key) is not None:
            bits.append(fmt.format(info[key]))
    return " · ".join(bits)


def render_report_html(
    figures: dict,
    run_info: dict | None = None,
    title: str = "lvo report",
    *,
    images: dict | None = None,
    notes: dict | None = None,
    extra: dict | None = None,
    across: list | None = None,
    links: dict | None = None,
) -> str:
    """The HTML page (a string): the same arguments as :func:`lvo.eval.report.render_report_md`
    (``images``' ReportImage PNG bytes embedded), and ``links`` {sequence: [(text, relative href)]}
    (e.g. each run's own report)."""
    images, notes, extra, links = images or {}, notes or {}, extra or {}, links or {}
    body = [f"<h1>{_e(title)}</h1>"]
    sections = rep._sections(figures, run_info) if (figures or run_info) else []
    names = [s for s, _, _ in sections if s is not None]
    if names:
        body.append(f'<p class="sub">{len(names)} sequence(s): {_e(", ".join(names))}</p>')
    if across:
        body += ['<section id="across-sequences"><h2>Across sequences</h2>'] + _across_html(across) + ["</section>"]
    for seq, figs, info in sections:
        slug = _slug(seq)
        body.append(f'<section class="sequence" id="seq-{slug}">')
        if seq is not None:
            body.append(f"<h2>Sequence {_e(seq)}</h2>")
        sub = _subtitle(info)
        if sub:
            body.append(f'<p class="sub">{_e(sub)}</p>')
        if info and info.get("verdict", "ok") != "ok":  # the run itself says its result means nothing
            body.append(f'<p class="sentence"><strong>Not a result</strong>: {_e(info.get("verdict_reason", ""))}.</p>')
        v = rep.verdict(figs, info, seq, extra.get(seq))
        if v.rows:
            body += _verdict_html(v, slug)
        groups: dict[str, list[rep.ReportImage]] = {}
        for img in images.get(seq, []):
            groups.setdefault(rep.IMAGE_KINDS.get(img.kind, img.kind), []).append(img)
        for heading, imgs in groups.items():
            body.append(f"<h3>{_e(heading)}</h3>")
            body.append('<div class="plots">' if heading == "Trajectory" else "<div>")
            body += [_image_html(img, slug) for img in imgs]
            body.append("</div>")
        for note in notes.get(seq, []):
            body.append(f'<p class="note">{_e(note)}.</p>')
        body += _links_html(links.get(seq, []))
        if figs:
            body += ["<details><summary>All trajectory figures</summary>"] + _figure_table_html(figs) + ["</details>"]
        if info:
            body += (
                [f'<details class="run-stats" id="run-stats-{slug}"><summary>Run statistics</summary>']
                + _stats_html(info, slug)
                + ["</details>"]
            )
        body.append("</section>")
    head = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title>",
        f"<style>{_STYLE}</style>",
        "</head><body>",
    ]
    return "\n".join(head + body + ["</body></html>", ""])


def write_report_html(
    path: str | Path, figures: dict, run_info: dict | None = None, title: str = "lvo report", **options
) -> Path:
    """Write :func:`render_report_html` to ``path`` atomically."""
    atomic_write_text(path, render_report_html(figures, run_info, title, **options))
    return Path(path)
