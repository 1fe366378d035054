"""``report.html``: one self-contained page per evaluated run (``fsn report RUN``; written at the end of every
``fsn run`` and ``fsn eval``), readable offline: styles, data and the few lines of script inlined, plots as
static SVG.

Sections: the run (config hash, versions, when), every stage's time, dev curve (epoch 0: the starting
weights) and logged training loss per step, for a run with ``strategies:`` its comparison (each strategy's observation-length x horizon minFDE
as a heat map and its difference to the reference, intervals excluding 0 outlined, with the comparison's
tables), else the convergence gate's verdict, Table 1 with its intervals (cells whose 95 % interval excludes 0
marked), the paper's numbers beside (labelled as quoted, not measured), Table 2, the label histograms, a scene
viewer (the evaluation's figure scenes: lanes, history, ground truth, the figure model's K modes and its chosen
horizon; arrow keys step through them) and the config. A part the run has not written yet (a stage missing,
no evaluation) is named in its place. Size: the viewer holds the figure scenes the evaluation kept (a handful),
so a page stays well under 1 MB whatever the run's size.
"""
from __future__ import annotations

import html
import json
import re
from pathlib import Path

import yaml

from fsn_plugin.io import atomic_write_text
from fsn_plugin.protocol import paper
from fsn_plugin.protocol.formatting import apm_confusion
from fsn_plugin.protocol.report import (gate_markdown, intervals, label_histograms, labels_markdown, load_results,
                                        table1, table2)

STYLE = """body{font:14px/1.45 system-ui,sans-serif;margin:24px auto;max-width:1200px;color:#222;padding:0 16px}
table{border-collapse:collapse;margin:8px 0 16px;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px;
text-align:right}th{background:#f3f3f3}td:first-child{text-align:left}td.excludes{background:#ffe7a8;
font-weight:600}.missing{color:#a33;font-style:italic}svg{background:#fff;border:1px solid #ddd;margin:4px}
.curves{display:flex;flex-wrap:wrap}pre{background:#f6f6f6;padding:8px;overflow:auto;font-size:12px}
canvas{border:1px solid #ccc;background:#fcfcfc}code{background:#f3f3f3;padding:0 3px}"""

VIEWER = """(function(){const scenes=JSON.parse(document.getElementById('scene-data').textContent);
const canvas=document.getElementById('scene-canvas'),ctx=canvas.getContext('2d'),label=document.getElementById('scene-label');
const palette=['#dd6b20','#805ad5','#319795','#d53f8c'],names=[],box=document.getElementById('scene-models');
scenes.forEach(s=>{(s.traj?[s.model||'FSN']:[]).concat(Object.keys(s.modes||{})).forEach(n=>{
if(!names.includes(n))names.push(n);});});
const colour=n=>palette[names.indexOf(n)%palette.length];
names.forEach(n=>{const l=document.createElement('label'),c=document.createElement('input');c.type='checkbox';
c.checked=true;c.dataset.model=n;c.onchange=()=>draw();l.style.color=colour(n);l.append(c,' '+n+' ');box.append(l);});
const shown=n=>{const c=box.querySelector('input[data-model="'+n+'"]');return !c||c.checked;};
let k=0;function draw(){const s=scenes[k];ctx.clearRect(0,0,canvas.width,canvas.height);let drawn=0;
const ok=p=>p&&typeof p[0]==='number'&&typeof p[1]==='number';
const seen=(tracks,valid)=>tracks.map((t,a)=>t.filter((p,i)=>valid[a][i]));
const mine=(tracks,valid)=>seen(tracks,valid).filter((t,a)=>s.focal[a]).flat();
const pts=[...(s.history?mine(s.history,s.history_valid):[]),...mine(s.future,s.valid)].filter(ok);
const xs=pts.map(p=>p[0]),ys=pts.map(p=>p[1]),pad=25;
const x0=Math.min(...xs)-pad,x1=Math.max(...xs)+pad,y0=Math.min(...ys)-pad,y1=Math.max(...ys)+pad;
const sc=0.92*Math.min(canvas.width/(x1-x0||1),canvas.height/(y1-y0||1));
const tx=p=>[canvas.width/2+(p[0]-(x0+x1)/2)*sc,canvas.height/2-(p[1]-(y0+y1)/2)*sc];
function line(points,color,width,alpha){const q=points.filter(ok);if(q.length<2)return;drawn++;
ctx.globalAlpha=alpha;ctx.strokeStyle=color;ctx.lineWidth=width;ctx.beginPath();q.forEach((p,i)=>{const t=tx(p);
i?ctx.lineTo(t[0],t[1]):ctx.moveTo(t[0],t[1]);});ctx.stroke();ctx.globalAlpha=1;}
(s.lanes||[]).forEach(l=>line(l,'#bbb',1,1));
if(s.history)seen(s.history,s.history_valid).forEach((h,a)=>line(h,'#2b6cb0',s.focal[a]?2.5:1,1));
seen(s.future,s.valid).forEach((f,a)=>line(f,'#2f855a',s.focal[a]?2.5:1,1));
const sets=Object.assign({},s.modes||{});if(s.traj)sets[s.model||'FSN']={traj:s.traj,probs:s.probs};
Object.keys(sets).forEach(name=>{if(!shown(name))return;const m=sets[name];m.traj.forEach((modes,a)=>{
if(!s.focal[a])return;modes.forEach((t,j)=>line(t,colour(name),1.5,
Math.max(0.25,Math.min(1,(m.probs&&m.probs[a]?m.probs[a][j]:1)*2))));});});
canvas.dataset.drawn=drawn;const chosen=(s.horizon||[]).filter((h,a)=>s.focal[a]);label.textContent='scene '+(k+1)+' of '+scenes.length+
' | chosen horizon of the agents to predict: '+chosen.join(', ')+' steps'+(s.label?', label: '+
s.label.filter((h,a)=>s.focal[a]).map(h=>h<0?'none':h).join(', ')+' steps':'')+' (keys: left / right)';}
document.addEventListener('keydown',e=>{if(e.key==='ArrowRight'){k=(k+1)%scenes.length;draw();}
if(e.key==='ArrowLeft'){k=(k+scenes.length-1)%scenes.length;draw();}});
document.getElementById('scene-next').onclick=()=>{k=(k+1)%scenes.length;draw();};
document.getElementById('scene-prev').onclick=()=>{k=(k+scenes.length-1)%scenes.length;draw();};draw();})();"""


def _inline(text: str) -> str:
    """Escaped text with Markdown's **bold** and `code` as HTML."""
    text = html.escape(text)
    text = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", text)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", text)


def markdown_html(markdown: str) -> str:
    """The Markdown the report module writes (headings, paragraphs, lists, pipe tables; images dropped) as
    HTML; a table cell ending in ``*`` (an interval that excludes 0) gets ``class="excludes"``."""
    out, table, items = [], [], []

    def flush():
        if table:
            rows = [r for r in table if not set(r.replace("|", "").strip()) <= set("-: ")]
            cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows]
            body = "".join("<tr>" + "".join(
                f"<td class=\"excludes\">{_inline(c)}</td>" if c.endswith("*") and i else f"<td>{_inline(c)}</td>"
                for i, c in enumerate(row)) + "</tr>" for row in cells[1:])
            head = "".join(f"<th>{_inline(c)}</th>" for c in cells[0])
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
            table.clear()
        if items:
            out.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in items) + "</ul>")
            items.clear()

    for line in markdown.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("- "):
            items.append(line[2:])
        elif line.startswith("#"):
            level = min(4, len(line) - len(line.lstrip("#")) + 1)
            out.append(f"<h{level}>{_inline(line.lstrip('#').strip())}</h{level}>")
        elif line.strip() and not line.startswith("!["):
            out.append(f"<p>{_inline(line)}</p>")
    flush()
    return "\n".join(out)


def svg_lines(series: dict[str, list[tuple[float, float]]], title: str, width: int = 360, height: int = 200,
              marked: dict[str, float] | None = None) -> str:
    """A line chart of each ``name -> [(x, y), ...]`` (``marked``: an x per name drawn as a dot: the kept epoch)."""
    points = [p for values in series.values() for p in values]
    if not points:
        return f'<p class="missing">{html.escape(title)}: no points</p>'
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    x0, x1, y0, y1 = min(xs), max(xs) or 1, min(ys), max(ys)
    left, top, w, h = 48, 22, width - 60, height - 44
    fx = lambda x: left + (x - x0) / ((x1 - x0) or 1) * w  # noqa: E731
    fy = lambda y: top + h - (y - y0) / ((y1 - y0) or 1) * h  # noqa: E731
    colors = ("#2b6cb0", "#dd6b20", "#2f855a", "#9b2c2c", "#6b46c1", "#2c7a7b")
    parts = [f'<svg width="{width}" height="{height}" role="img"><title>{html.escape(title)}</title>',
             f'<text x="{left}" y="14" font-size="12">{html.escape(title)}</text>',
             f'<text x="2" y="{top + 8}" font-size="10">{y1:.3g}</text>',
             f'<text x="2" y="{top + h}" font-size="10">{y0:.3g}</text>',
             f'<text x="{left}" y="{height - 4}" font-size="10">{x0:g}</text>',
             f'<text x="{left + w - 20}" y="{height - 4}" font-size="10">{x1:g}</text>',
             f'<rect x="{left}" y="{top}" width="{w}" height="{h}" fill="none" stroke="#ddd"/>']
    for i, (name, values) in enumerate(series.items()):
        color = colors[i % len(colors)]
        path = " ".join(f"{fx(x):.1f},{fy(y):.1f}" for x, y in values)
        parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.5" points="{path}"/>')
        if marked and name in marked:
            kept = dict(values).get(marked[name])
            if kept is not None:
                parts.append(f'<circle cx="{fx(marked[name]):.1f}" cy="{fy(kept):.1f}" r="3.5" fill="{color}"/>')
        parts.append(f'<text x="{left + w - 110}" y="{top + 12 + 12 * i}" font-size="10" fill="{color}">'
                     f'{html.escape(name)}</text>')
    return "".join(parts) + "</svg>"


def svg_bars(counts: dict[str, int], title: str, width: int = 360, height: int = 160) -> str:
    """A bar chart of ``label -> count`` in the given order."""
    top, left, h = 22, 8, height - 48
    peak = max(counts.values()) if counts else 0
    step = (width - 2 * left) / max(1, len(counts))
    parts = [f'<svg width="{width}" height="{height}" role="img"><title>{html.escape(title)}</title>',
             f'<text x="{left}" y="14" font-size="12">{html.escape(title)}</text>']
    for i, (name, value) in enumerate(counts.items()):
        bar = 0 if not peak else value / peak * h
        x = left + i * step
        parts.append(f'<rect x="{x + 2:.1f}" y="{top + h - bar:.1f}" width="{step - 4:.1f}" height="{bar:.1f}" '
                     f'fill="#2b6cb0"/><text x="{x + 2:.1f}" y="{top + h + 12}" font-size="10">{html.escape(name)}</text>'
                     f'<text x="{x + 2:.1f}" y="{top + h + 24}" font-size="9" fill="#555">{value}</text>')
    return "".join(parts) + "</svg>"


def svg_heatmap(title: str, rows: list[int], columns: list[int], values: dict, diverging: bool = False,
                marked: set | None = None, cell: int = 34, row_prefix: str = "L", digits: int = 2) -> str:
    """A table of colours, ``values[(row, column)]`` (None: grey): rows (named ``row_prefix`` + row; the
    observation lengths by default), columns the horizons (steps); sequential blues, or ``diverging`` blue
    (below 0) to red; ``marked`` cells outlined; each value written with ``digits`` decimals."""
    numbers = [v for v in values.values() if v is not None]
    low, high = (min(numbers), max(numbers)) if numbers else (0.0, 1.0)
    bound = max(abs(low), abs(high)) or 1.0
    left, top = 40, 34
    width, height = max(left + cell * len(columns) + 8, 7 * len(title)), top + cell * len(rows) + 8
    parts = [f'<svg width="{width}" height="{height}" role="img"><title>{html.escape(title)}</title>',
             f'<text x="2" y="12" font-size="12">{html.escape(title)}</text>']
    for j, column in enumerate(columns):
        parts.append(f'<text x="{left + j * cell + 4}" y="{top - 6}" font-size="9">{column}</text>')
    for i, row in enumerate(rows):
        parts.append(f'<text x="2" y="{top + i * cell + cell / 2 + 3:.0f}" font-size="9">{row_prefix}{row}</text>')
        for j, column in enumerate(columns):
            value = values.get((row, column))
            if value is None:
                color = "#ddd"
            elif diverging:
                t = max(-1.0, min(1.0, value / bound))
                color = f"rgb({255 if t > 0 else round(255 * (1 + t))},{round(255 * (1 - abs(t)))}," \
                        f"{255 if t < 0 else round(255 * (1 - t))})"
            else:
                t = (value - low) / ((high - low) or 1)
                color = f"rgb({round(235 - 190 * t)},{round(242 - 150 * t)},255)"
            outline = ' stroke="#000" stroke-width="2"' if marked and (row, column) in marked else ""
            parts.append(f'<rect x="{left + j * cell}" y="{top + i * cell}" width="{cell - 1}" height="{cell - 1}" '
                         f'fill="{color}"{outline}/>')
            if value is not None:
                parts.append(f'<text x="{left + j * cell + 2}" y="{top + i * cell + cell / 2 + 3:.0f}" '
                             f'font-size="8">{value:.{digits}f}</text>')
    return "".join(parts) + "</svg>"


def _strategies(out_dir: Path) -> str:
    """The comparison of a run with ``strategies:``: its tables and, per strategy, the observation-length x
    horizon minFDE map and its difference to the reference (intervals excluding 0 outlined)."""
    summary = json.loads((out_dir / "comparison.json").read_text())
    meta = summary["meta"]
    lengths, horizons, reference = meta["lengths"], meta["table_horizons"], meta["reference"]
    maps = []
    for name in meta["order"]:
        entry = summary["strategies"][name]
        fde = {(L, h): (entry["cells"][str(L)][str(h)]["minFDE"] or [None])[0] for L in lengths for h in horizons}
        maps.append(svg_heatmap(f"{name}: minFDE (m)", lengths, horizons, fde))
        versus = entry.get("vs_reference")
        if versus:
            diff = {(L, h): (versus["cells"][str(L)][str(h)]["minFDE"] or {}).get("mean") for L in lengths for h in horizons}
            marked = {(L, h) for L in lengths for h in horizons
                      if (versus["cells"][str(L)][str(h)]["minFDE"] or {}).get("excludes_zero")}
            maps.append(svg_heatmap(f"{name} − {reference} (m)", lengths, horizons, diff, diverging=True, marked=marked))
    tables = markdown_html((out_dir / "comparison.md").read_text()) if (out_dir / "comparison.md").exists() else ""
    return f'<div class="curves">{"".join(maps)}</div>{tables}'


MAX_POINTS = 200  # per train-loss curve: longer ones are averaged in bins


def train_losses(run_dir: Path) -> dict[str, list[tuple[float, float]]]:
    """Each stage's logged training loss (``<stage>/total`` of ``logs/csv/*/metrics.csv``, the per-step terms
    the loggers write) against its step, averaged into at most :data:`MAX_POINTS` bins."""
    import csv

    series: dict[str, list[tuple[float, float]]] = {}
    for path in sorted((run_dir / "logs" / "csv").glob("*/metrics.csv")):
        with path.open() as handle:
            for row in csv.DictReader(handle):
                for key, value in row.items():
                    if key and key.endswith("/total") and value:
                        series.setdefault(key[: -len("/total")], []).append((float(row["step"]), float(value)))
    binned = {}
    for stage, points in series.items():
        size = max(1, -(-len(points) // MAX_POINTS))
        binned[stage] = [(points[i][0], sum(v for _, v in points[i:i + size]) / len(points[i:i + size]))
                         for i in range(0, len(points), size)]
    return binned


def _stages(manifest: dict, run_dir: Path) -> str:
    rows = ["| stage | status | seconds | epochs budget | stopped | kept |", "|---|---|---|---|---|---|"]
    curves, kept = {}, {}
    for name, entry in manifest["stages"].items():
        seconds = entry.get("seconds")
        rows.append(f"| {name} | {entry.get('status', '?')} | {'-' if seconds is None else f'{seconds:.1f}'} | "
                    f"{entry.get('budget', '-')} | {entry.get('stopped_epoch', '-')} | {entry.get('best_epoch', '-')} |")
        if entry.get("curve"):
            curves[name] = [(float(x), float(y)) for x, y in entry["curve"]]
            if entry.get("best_epoch") is not None:
                kept[name] = float(entry["best_epoch"])
    charts = "".join(svg_lines({name: values}, f"{name}: dev metric per epoch", marked=kept) for name, values in curves.items())
    losses = "".join(svg_lines({name: values}, f"{name}: training loss per step") for name, values in
                     train_losses(run_dir).items())
    return markdown_html("\n".join(rows)) + f'<div class="curves">{charts}</div><div class="curves">{losses}</div>'


def _labels(results: dict) -> str:
    charts = "".join(svg_bars(histogram, title) for title, histogram in label_histograms(results))
    return f'<div class="curves">{charts}{_confusion(results)}</div>' + markdown_html(labels_markdown(results))


def _confusion(results: dict) -> str:
    """Table 1's FSN: its APM's horizons (columns) against the labels (rows) of the agents to predict, counts."""
    found = apm_confusion(results)
    if found is None:
        return ""
    horizons, counts, accuracy, chance = found
    values = {(label, chosen): counts[i][j] for i, label in enumerate(horizons) for j, chosen in enumerate(horizons)}
    return svg_heatmap(f"APM horizon (columns) vs label (rows): accuracy {accuracy:.2f}, chance {chance:.2f}",
                       horizons, horizons, values, row_prefix="", digits=0)


def _compact(value):
    """``value`` for the page: every float to the millimetre (positions in m, probabilities to 1e-3), every
    non-finite one as None (JSON.parse accepts no NaN)."""
    if isinstance(value, float):
        return round(value, 3) if value == value and abs(value) != float("inf") else None
    if isinstance(value, list):
        return [_compact(v) for v in value]
    if isinstance(value, dict):
        return {k: _compact(v) for k, v in value.items()}
    return value


def _scenes(figures: list) -> str:
    if not figures:
        return '<p class="missing">no figure scenes: the evaluation kept none (output.plots off)</p>'
    data = json.dumps(_compact(figures), separators=(",", ":")).replace("</", "<\\/")
    return ('<p id="scene-label"></p><p><button id="scene-prev">previous</button> <button id="scene-next">next'
            '</button> modes of: <span id="scene-models"></span></p>'
            '<canvas id="scene-canvas" width="640" height="480"></canvas>'
            '<p>Lanes grey, history blue, ground truth green, each model\'s K modes in its colour (opacity: '
            'probability; FSN\'s end at the chosen horizon); agents to predict drawn thick.</p>'
            f'<script type="application/json" id="scene-data">{data}</script><script>{VIEWER}</script>')


def render(run_dir: Path, out_dir: Path | None = None) -> str:
    """The report page of the run at ``run_dir`` for its evaluation in ``out_dir`` (default: the run's own)."""
    out_dir = out_dir or run_dir
    manifest = json.loads((run_dir / "manifest.json").read_text())
    missing = [name for name, entry in manifest["stages"].items() if entry.get("status") != "done"]
    title = f"{manifest['config'].get('name', run_dir.name)}" + (f" / {out_dir.name}" if out_dir != run_dir else "")
    versions = ", ".join(f"{k} {v}" for k, v in manifest.get("versions", {}).items())
    body = [f"<h1>FSN run report: {html.escape(title)}</h1>",
            f"<p>adapter <code>{html.escape(str(manifest['config'].get('adapter')))}</code>, data "
            f"<code>{html.escape(str(manifest['config']['data'].get('format')))}</code>, config hash "
            f"<code>{manifest.get('config_hash')}</code>, created {manifest.get('created')} on "
            f"{html.escape(manifest.get('machine', 'a machine not recorded'))}; {html.escape(versions)}</p>"]
    if missing:
        body.append(f'<p class="missing">stage{"s" if len(missing) > 1 else ""} not done yet: '
                    f'{html.escape(", ".join(missing))}</p>')
    body += ["<h2>Stages</h2>", _stages(manifest, run_dir)]
    results_path = out_dir / "results.json"
    if (out_dir / "comparison.json").exists():
        body += ["<h2>Strategies: observation length x horizon</h2>", _strategies(out_dir)]
    elif not results_path.exists():
        body.append('<p class="missing">no results: stage eval has not run (fsn run finishes it)</p>')
    else:
        results = load_results(results_path)
        quoted = paper.markdown(results["meta"]["adapter"], paper.dataset_of(results["meta"]))
        body += ["<h2>Table 1</h2>", markdown_html(table1(results)[0]), markdown_html(intervals(results)[0]),
                 "<h3>The paper's numbers (quoted, not measured)</h3>",
                 markdown_html(quoted) if quoted else '<p class="missing">the paper reports none for this backbone '
                 'and metric</p>', markdown_html(gate_markdown(results["gate"])),
                 "<h2>Table 2</h2>", markdown_html(table2(results)[0]), "<h2 id=\"labels\">Labels</h2>", _labels(results),
                 "<h2 id=\"scenes\">Scenes</h2>", _scenes(results.get("figures") or [])]
    body += ["<h2>Config</h2>", "<details><summary>the run's config, every key (click to open)</summary>"
             f"<pre>{html.escape(yaml.safe_dump(manifest['config'], sort_keys=False))}</pre></details>"]
    return (f"<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>")


def write_report(run_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write ``report.html`` into ``out_dir`` (default ``run_dir``) atomically; returns its path."""
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir
    path = out_dir / "report.html"
    atomic_write_text(path, render(run_dir, out_dir))
    return path
