"""Self-contained HTML reports: images embedded as base64 data URIs, no scripts, no external
resources, so the file opens offline and can be mailed or archived as one file."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1100px;color:#222}
h1{font-size:1.5em} h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6em 0} td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3} td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #eee} .note{color:#8a5a00} code{background:#f6f6f6;padding:0 .2em}
.fail{color:#b00020}
"""


def embed_png(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode()


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3g}"
    return html.escape(str(v))


def table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c if str(c).startswith('<a ') else _fmt(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def metrics_table(metrics: dict) -> str:
    rows = []
    for name, m in metrics.get("estimators", {}).items():
        r, mx = m["rmse_deg"], m["max_deg"]
        nees = m.get("nees_inside_95")
        rows.append([name, r["roll"], r["pitch"], r["yaw"], r.get("tilt"), r["total"], mx["total"], m["heading_drift_deg_per_min"],
                     m.get("nees_mean"), None if nees is None else f"{100 * nees:.0f} %"])
    if not rows:
        return "<p class='note'>No ground truth: no error metrics (the estimators are compared in the plots).</p>"
    return table(["estimator", "RMSE roll", "RMSE pitch", "RMSE yaw", "RMSE tilt", "RMSE total", "max total",
                  "heading drift [deg/min]", "NEES mean", "NEES inside 95 %"], rows)


def flight_report(name: str, metrics: dict, images: list[tuple[str, Path]], facts: list[tuple[str, str]]) -> str:
    """One flight: facts (key, value), the metrics table, then every image with its caption."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>flightfuse: {html.escape(name)}</title>"
             f"<style>{STYLE}</style></head><body><h1>flightfuse report: {html.escape(name)}</h1>"]
    parts.append(table(["", ""], [[k, v] for k, v in facts]))
    parts.append("<h2>Attitude error against truth [deg]</h2>" + metrics_table(metrics))
    notes = list(metrics.get("notes", [])) + list(metrics.get("noise", {}).get("flags", []))
    notes += list(metrics.get("initialisation", {}).get("notes", []))
    if notes:
        parts.append("<ul>" + "".join(f"<li class='note'>{html.escape(n)}</li>" for n in notes) + "</ul>")
    for caption, path in images:
        parts.append(f"<h2>{html.escape(caption)}</h2><img alt='{html.escape(caption)}' src='{embed_png(path)}'>")
    parts.append("<h2>metrics.json</h2><pre>" + html.escape(json.dumps(metrics, indent=1)[:20000]) + "</pre>")
    parts.append("</body></html>")
    return "".join(parts)


def batch_report(rows: list[dict], columns: list[str], failures: list[tuple[str, str]], image: Path | None) -> str:
    """Every flight in one table (name links to its own report), failures listed with their error."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>flightfuse batch report</title>"
             f"<style>{STYLE}</style></head><body><h1>flightfuse batch report</h1>"
             f"<p>{len(rows)} flight(s) processed, {len(failures)} failed.</p>"]
    body = []
    for r in rows:
        link = f"<a href='{html.escape(r['flight'])}/report.html'>{html.escape(r['flight'])}</a>"
        body.append([link] + [r.get(c) for c in columns])
    parts.append(table(["flight"] + columns, body))
    if failures:
        parts.append("<h2>Failed</h2><ul>" + "".join(
            f"<li class='fail'><b>{html.escape(n)}</b>: {html.escape(e)}</li>" for n, e in failures) + "</ul>")
    if image is not None:
        parts.append(f"<h2>Total-angle RMSE by flight</h2><img alt='rmse' src='{embed_png(image)}'>")
    parts.append("</body></html>")
    return "".join(parts)
