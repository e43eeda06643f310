"""One description of a report, two renderings: Markdown with PNGs and one self-contained HTML page.

A :class:`Document` is a list of blocks (headings, text, tables, figures, heat maps, images, step
toggles). :meth:`Document.write` renders it into a folder as ``report.md`` (figures drawn with
matplotlib) and ``index.html``: interactive plots drawn by Plotly.js, whose cartesian bundle
(``js/plotly-cartesian.min.js``, MIT licence, shipped with the package) is inlined, so the page needs
no network when it is viewed. Plotly.js is chosen for what these reports need out of the box: log
and linear axes with box zoom, legend toggles, hover values, heat maps, one inlinable file, and a
long-maintained release line; its cartesian bundle holds all of that at a third of the full
bundle's size and start-up time. The figures' data sit in a JSON block read by ``JSON.parse``.

Spectra are written as the indices of their DFT bins on the figure's frequency grid, values with
:data:`DIGITS` significant digits.
"""
from __future__ import annotations

import base64
import html
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PLOTLY_JS = Path(__file__).parent / "js" / "plotly-cartesian.min.js"
"""Plotly.js's cartesian bundle (scatter, heat map and the other 2-D traces), inlined into every page."""

DIGITS = 4
"""Significant digits of the y values written into the page (x values: 7, or grid indices)."""


@dataclass
class Trace:
    """One curve of a panel.

    Attributes
    ----------
    name : str
        Legend entry.
    x : ndarray or (str, ndarray of int)
        The x values, or (key, k): the points ``f0 + k df`` of the figure's evenly spaced grid
        ``key`` (:attr:`Figure.grids`; a DFT's bins written as their indices).
    y : ndarray
    group : str
        The step (model) this curve belongs to: the page's step toggles show and hide every curve of
        a group at once; "" for curves of the record.
    style : {"line", "dash", "dot", "markers", "lines+markers"}
    visible : bool
        Drawn when the page opens (else listed in the legend, drawn on a click).
    text : list of str, optional
        Hover text per point.
    """

    name: str
    x: object
    y: np.ndarray
    group: str = ""
    style: str = "line"
    visible: bool = True
    text: list | None = None


@dataclass
class Panel:
    """One plot: its curves, axes and vertical marks (record lines)."""

    title: str
    traces: list
    xlabel: str = ""
    ylabel: str = ""
    xlog: bool = False
    ylog: bool = False
    marks: list = field(default_factory=list)
    """(x, hover label) of vertical lines."""
    categories: list | None = None
    """Tick labels of a categorical x axis (x values 0, 1, ...)."""


@dataclass
class Figure:
    """Panels stacked one below the other (one PNG in Markdown; one zoomable plot each in HTML)."""

    key: str
    title: str
    panels: list
    caption: str = ""
    grids: dict = field(default_factory=dict)
    """Evenly spaced x grids by key: (f0, df)."""


@dataclass
class Heatmap:
    """A labelled square matrix (a correlation matrix), colours from -1 to 1."""

    key: str
    title: str
    labels: list
    matrix: np.ndarray


@dataclass
class Table:
    """Rows of cells (str, int or float; floats shown with ``fmt``); sortable by a header click."""

    header: list
    rows: list
    sortable: bool = False
    fmt: str = ".4g"


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Text:
    """A paragraph with Markdown's ``code`` and **bold**."""

    text: str


@dataclass
class Code:
    """Preformatted text."""

    text: str


@dataclass
class Image:
    """An existing PNG of the report folder (embedded in the page)."""

    title: str
    path: Path


@dataclass
class Toggles:
    """Check boxes that show or hide every curve of each group (step) in every figure."""

    groups: list


@dataclass
class Document:
    title: str
    blocks: list = field(default_factory=list)

    def add(self, *blocks):
        self.blocks.extend(blocks)
        return self

    # -- Markdown --------------------------------------------------------------------------
    def markdown(self, out: Path) -> str:
        """The Markdown text; each figure drawn into ``out/<key>.png``."""
        md = [f"# {self.title}", ""]
        for b in self.blocks:
            if isinstance(b, Heading):
                md += ["#" * b.level + " " + b.text, ""]
            elif isinstance(b, Text):
                md += [b.text, ""]
            elif isinstance(b, Code):
                md += ["```", b.text, "```", ""]
            elif isinstance(b, Table):
                md += _md_table(b.header, [[_cell(c, b.fmt) for c in r] for r in b.rows]) + [""]
            elif isinstance(b, Figure):
                _png(b, out / f"{b.key}.png")
                md += [f"![{b.title}]({b.key}.png)", ""] + ([b.caption, ""] if b.caption else [])
            elif isinstance(b, Heatmap):
                md += [f"{b.title}:", ""] + _md_table([""] + list(b.labels),
                                                     [[n] + [_cell(v, ".3f") for v in row]
                                                      for n, row in zip(b.labels, np.asarray(b.matrix))]) + [""]
            elif isinstance(b, Image):
                md += [f"![{b.title}]({b.path.name})", ""]
        return "\n".join(md)

    # -- HTML ------------------------------------------------------------------------------
    def html(self) -> str:
        """The self-contained page."""
        body, figs = [], []
        for b in self.blocks:
            if isinstance(b, Heading):
                body.append(f"<h{b.level}>{_inline(b.text)}</h{b.level}>")
            elif isinstance(b, Text):
                body.append(f"<p>{_inline(b.text)}</p>")
            elif isinstance(b, Code):
                body.append(f"<pre>{html.escape(b.text)}</pre>")
            elif isinstance(b, Table):
                body.append(_html_table(b))
            elif isinstance(b, Toggles):
                boxes = "".join(f'<label><input type="checkbox" class="step-toggle" data-group="{html.escape(g)}"'
                                f' checked> {html.escape(g)}</label> ' for g in b.groups)
                body.append(f'<div class="toggles">Models drawn: {boxes}</div>')
            elif isinstance(b, Figure):
                if b.title:
                    body.append(f"<h3>{html.escape(b.title)}</h3>")
                if b.caption:
                    body.append(f"<p>{_inline(b.caption)}</p>")
                for i, p in enumerate(b.panels):
                    body.append(f'<div class="plot" id="{b.key}-{i}"></div>')
                figs.append(_fig_json(b))
            elif isinstance(b, Heatmap):
                body.append(f"<h3>{html.escape(b.title)}</h3>")
                body.append(f'<div class="plot heat" id="{b.key}"></div>')
                figs.append(_heat_json(b))
            elif isinstance(b, Image):
                data = base64.b64encode(b.path.read_bytes()).decode()
                body.append(f'<h3>{html.escape(b.title)}</h3><img alt="{html.escape(b.title)}" '
                            f'src="data:image/png;base64,{data}">')
        data = f"[{','.join(figs)}]".replace("</", "<\\/")   # JSON's escape of '/' keeps </script> out
        return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{_CSS}</style>"
                f"<script>{PLOTLY_JS.read_text(encoding='utf-8')}</script></head><body>\n"
                f"<h1>{html.escape(self.title)}</h1>\n" + "\n".join(body)
                + f'\n<script type="application/json" id="peterfmu-figures">{data}</script>'
                f"\n<script>{_JS}</script></body></html>\n")

    def write(self, out_dir) -> Path:
        """``out_dir/report.md`` (with its PNGs) and ``out_dir/index.html``; returns the Markdown's path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        md = out / "report.md"
        md.write_text(self.markdown(out))
        (out / "index.html").write_text(self.html(), encoding="utf-8")
        return md


# -- helpers -------------------------------------------------------------------------------
def _cell(c, fmt):
    if isinstance(c, (bool, np.bool_)):
        return "yes" if c else "no"
    if isinstance(c, (float, np.floating)):
        return "-" if not np.isfinite(c) else format(float(c), fmt)
    return "" if c is None else str(c)


def _md_table(header, rows):
    esc = [[str(c).replace("|", "\\|") for c in r] for r in [header] + rows]
    return ["| " + " | ".join(esc[0]) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |"
                                                                            for r in esc[1:]]


def _inline(text):
    t = html.escape(text)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)


def _html_table(t: Table) -> str:
    cls = ' class="sortable"' if t.sortable else ""
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in t.header)
    rows = []
    for r in t.rows:
        cells = []
        for c in r:
            num = isinstance(c, (int, float, np.integer, np.floating)) and not isinstance(c, (bool, np.bool_))
            key = f' data-v="{float(c)!r}"' if num and np.isfinite(c) else ""
            cells.append(f"<td{key}>{_inline(_cell(c, t.fmt))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table{cls}><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _num(a, digits=DIGITS) -> str:
    """A JSON array of ``a`` with ``digits`` significant digits (NaN and inf as null)."""
    a = np.asarray(a, float).ravel()
    return "[" + ",".join(format(v, f".{digits}g") if np.isfinite(v) else "null" for v in a) + "]"


def _x(f: Figure, x):
    """The x values of a trace (a grid's points resolved)."""
    if isinstance(x, tuple):
        f0, df = f.grids[x[0]]
        return f0 + df * np.asarray(x[1], float)
    return np.asarray(x, float)


def _fig_json(f: Figure) -> str:
    xs = "{" + ",".join(f"{json.dumps(k)}:{json.dumps([float(v[0]), float(v[1])])}" for k, v in f.grids.items()) + "}"
    panels = []
    for i, p in enumerate(f.panels):
        traces = []
        for t in p.traces:
            if isinstance(t.x, tuple):
                x = f'{{"grid":{json.dumps(t.x[0])},"k":[{",".join(str(int(k)) for k in t.x[1])}]}}'
            else:
                x = _num(t.x, 7)
            extra = f',"text":{json.dumps(t.text)}' if t.text is not None else ""
            traces.append(f'{{"name":{json.dumps(t.name)},"x":{x},"y":{_num(t.y)},"group":{json.dumps(t.group)},'
                          f'"style":{json.dumps(t.style)},"visible":{json.dumps(bool(t.visible))}{extra}}}')
        axes = {"title": p.title, "xlabel": p.xlabel, "ylabel": p.ylabel, "xlog": p.xlog, "ylog": p.ylog,
                "marks": [[float(x), str(s)] for x, s in p.marks], "categories": p.categories}
        panels.append(f'{{"id":{json.dumps(f"{f.key}-{i}")},"axes":{json.dumps(axes)},"traces":[{",".join(traces)}]}}')
    return f'{{"kind":"figure","xs":{xs},"panels":[{",".join(panels)}]}}'


def _heat_json(h: Heatmap) -> str:
    rows = ",".join(_num(r) for r in np.asarray(h.matrix, float))
    return f'{{"kind":"heatmap","id":{json.dumps(h.key)},"labels":{json.dumps(list(h.labels))},"z":[{rows}]}}'


def _png(f: Figure, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(f.panels)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.4 * n + 0.6), squeeze=False)
    styles = {"line": "-", "dash": "--", "dot": ":", "markers": "o", "lines+markers": "o-"}
    for ax, p in zip(axes[:, 0], f.panels):
        for t in p.traces:
            ax.plot(_x(f, t.x), t.y, styles.get(t.style, "-"), lw=0.8, ms=3, label=t.name)
        for x, _ in p.marks:
            ax.axvline(x, color="r", lw=0.3, alpha=0.5)
        if p.xlog:
            ax.set_xscale("log")
        if p.ylog:
            ax.set_yscale("log")
        if p.categories:
            ax.set_xticks(range(len(p.categories)), p.categories, rotation=15, fontsize=7)
        ax.set_title(p.title, fontsize=9)
        ax.set_xlabel(p.xlabel, fontsize=8)
        ax.set_ylabel(p.ylabel, fontsize=8)
        if p.traces:
            ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


_CSS = """body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}td,th{border:1px solid #ccc;padding:2px 6px}
th{background:#f0f0f0}table.sortable th{cursor:pointer}table.sortable th:after{content:" \\2195";color:#999}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.85em}.plot{height:340px}.heat{height:480px}
.toggles{position:sticky;top:0;background:#fff;padding:.4em 0;z-index:10;border-bottom:1px solid #ddd}
.toggles label{margin-right:1em}img{max-width:100%}"""

_JS = r"""
const FIGURES = JSON.parse(document.getElementById('peterfmu-figures').textContent);
const STYLE = {line: ['lines', 'solid'], dash: ['lines', 'dash'], dot: ['lines', 'dot'],
               markers: ['markers', 'solid'], 'lines+markers': ['lines+markers', 'solid']};
function shown(group) {
  const box = document.querySelector('.step-toggle[data-group="' + CSS.escape(group) + '"]');
  return !box || box.checked;
}
function drawFigure(f) {
  for (const p of f.panels) {
    const a = p.axes;
    const data = p.traces.map(t => {
      const [mode, dash] = STYLE[t.style] || STYLE.line;
      let x = t.x;
      if (x && x.grid !== undefined) { const g = f.xs[x.grid]; x = x.k.map(k => g[0] + k * g[1]); }
      const tr = {type: 'scatter', x: x, y: t.y, name: t.name,
                  mode: mode, line: {dash: dash, width: 1.2}, marker: {size: 6},
                  visible: t.visible ? (shown(t.group) ? true : false) : 'legendonly',
                  meta: {group: t.group, init: t.visible ? true : 'legendonly'}, legendgroup: t.group || t.name};
      if (t.text) { tr.text = t.text; tr.hovertemplate = '%{text}<extra></extra>'; }
      return tr;
    });
    const shapes = a.marks.map(m => ({type: 'line', xref: 'x', yref: 'paper', x0: m[0], x1: m[0], y0: 0, y1: 1,
                                      line: {color: 'rgba(200,0,0,0.35)', width: 1}}));
    if (a.marks.length) {
      data.push({type: 'scatter', mode: 'markers', x: a.marks.map(m => m[0]), y: a.marks.map(() => 1),
                 yaxis: 'y2', text: a.marks.map(m => m[1]), hovertemplate: '%{text}<extra></extra>',
                 marker: {color: 'rgba(200,0,0,0.6)', symbol: 'triangle-down', size: 8},
                 name: 'record lines', meta: {group: ''}, showlegend: true});
    }
    const layout = {title: {text: a.title, font: {size: 13}}, margin: {l: 70, r: 20, t: 35, b: 45},
                    xaxis: {title: {text: a.xlabel}, type: a.xlog ? 'log' : 'linear'},
                    yaxis: {title: {text: a.ylabel}, type: a.ylog ? 'log' : 'linear', exponentformat: 'e'},
                    yaxis2: {overlaying: 'y', range: [0, 1.05], visible: false, fixedrange: true},
                    shapes: shapes, legend: {font: {size: 10}}, hovermode: 'closest'};
    if (a.categories) {
      layout.xaxis.tickvals = a.categories.map((_, i) => i);
      layout.xaxis.ticktext = a.categories;
    }
    Plotly.newPlot(p.id, data, layout, {responsive: true, displaylogo: false});
  }
}
function drawHeatmap(h) {
  Plotly.newPlot(h.id, [{type: 'heatmap', z: h.z, x: h.labels, y: h.labels, zmin: -1, zmax: 1,
                         colorscale: 'RdBu', reversescale: true, hovertemplate: '%{y} / %{x}: %{z:.3f}<extra></extra>'}],
                 {margin: {l: 110, r: 20, t: 10, b: 110}, yaxis: {autorange: 'reversed'}},
                 {responsive: true, displaylogo: false});
}
function applyToggles() {
  for (const f of FIGURES) {
    if (f.kind !== 'figure') continue;
    for (const p of f.panels) {
      const gd = document.getElementById(p.id);
      const idx = [], vis = [];
      gd.data.forEach((t, i) => {
        const g = t.meta && t.meta.group;
        if (g) { idx.push(i); vis.push(shown(g) ? t.meta.init : false); }
      });
      if (idx.length) Plotly.restyle(gd, {visible: vis}, idx);
    }
  }
}
function sortTable(th) {
  const table = th.closest('table'), body = table.tBodies[0], col = th.cellIndex;
  const dir = th.dataset.dir === 'asc' ? -1 : 1;
  th.dataset.dir = dir === 1 ? 'asc' : 'desc';
  const key = td => td.dataset.v !== undefined ? parseFloat(td.dataset.v) : td.textContent;
  const rows = Array.from(body.rows);
  rows.sort((r, s) => {
    const a = key(r.cells[col]), b = key(s.cells[col]);
    if (typeof a === 'number' && typeof b === 'number') return dir * (a - b);
    if (typeof a === 'number') return -1;
    if (typeof b === 'number') return 1;
    return dir * String(a).localeCompare(String(b));
  });
  rows.forEach(r => body.appendChild(r));
}
document.querySelectorAll('table.sortable th').forEach(th => th.addEventListener('click', () => sortTable(th)));
document.querySelectorAll('.step-toggle').forEach(b => b.addEventListener('change', applyToggles));
for (const f of FIGURES) { if (f.kind === 'figure') drawFigure(f); else drawHeatmap(f); }
window.peterfmuReady = true;
"""
