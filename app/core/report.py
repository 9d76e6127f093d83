"""Reports from saved metrics: ``report.md`` and a self-contained ``report.html`` (images embedded).

Reports read only ``metrics.json`` and the files it lists, so ``slamlab report`` can compare saved
runs without re-running anything.
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from app.core.errors import DataError

# Columns shown first in the headline table when present; other scalar fields follow.
PREFERRED_COLUMNS = (
    "kind", "ate_rmse_m", "ate_rmse_aligned_m", "rpe_trans_rmse_m_per_s", "rpe_rot_rmse_deg_per_s",
    "landmark_rmse_m", "nees_mean", "runtime_s", "step_ms.median", "step_ms.p95", "step_ms.max", "fps",
    "finish_s", "iteration_ms.median",
)
HIDDEN_COLUMNS = frozenset({"final_pose", "final_landmarks", "per_run", "step_unit"})

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #444}h2{margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:0.6em 0;font-size:0.9em;overflow-x:auto;display:block}
th,td{border:1px solid #ccc;padding:3px 8px;text-align:right;white-space:nowrap}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#555}code{background:#f4f4f4;padding:0 3px}
"""


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if key in HIDDEN_COLUMNS:
            continue
        if isinstance(v, dict):
            out.update(_flatten(v, f"{key}."))
        elif v is None or isinstance(v, (int, float, str, bool)):
            out[key] = v
    return out


def fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v == 0:
            return "0"
        if abs(v) >= 1e4 or abs(v) < 1e-3:
            return f"{v:.3e}"
        return f"{v:.4g}"
    return str(v)


def estimator_table(estimators: dict[str, dict[str, Any]], max_columns: int = 14) -> tuple[list[str], list[list[str]]]:
    flat = {name: _flatten(entry) for name, entry in estimators.items()}
    present: list[str] = []
    for col in PREFERRED_COLUMNS:
        if any(col in f for f in flat.values()):
            present.append(col)
    for f in flat.values():
        for col in f:
            if col not in present and isinstance(f[col], (int, float)) and not isinstance(f[col], bool):
                present.append(col)
    present = present[:max_columns]
    rows = [[name] + [fmt(f.get(c)) for c in present] for name, f in flat.items()]
    return ["estimator"] + present, rows


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _final_pose_rows(estimators: dict[str, dict[str, Any]]) -> list[list[str]]:
    rows = []
    for name, e in estimators.items():
        pose = e.get("final_pose")
        if pose is not None:
            rows.append([name, " ".join(f"{float(v):.4f}" for v in pose)])
    return rows


def _landmark_rows(estimators: dict[str, dict[str, Any]], limit: int = 60) -> tuple[list[str], list[list[str]]]:
    names = [n for n, e in estimators.items() if e.get("final_landmarks")]
    if not names:
        return [], []
    ids = sorted({int(i) for n in names for i in estimators[n]["final_landmarks"]})[:limit]
    rows = []
    for i in ids:
        row = [str(i)]
        for n in names:
            lm = estimators[n]["final_landmarks"].get(str(i))
            row.append("–" if lm is None else ", ".join(f"{float(v):.3f}" for v in lm))
        rows.append(row)
    return ["landmark"] + names, rows


def load_metrics(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        raise DataError(path, "not found: is this a finished slamlab run folder?")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(path, f"invalid JSON: {exc.msg}", line=exc.lineno) from None


def render_run_report(run_dir: Path, metrics: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` for one run folder."""
    run_dir = Path(run_dir)
    title = f"slamlab report — {metrics.get('experiment', '?')}"
    ests = metrics.get("estimators", {})
    header, rows = estimator_table(ests)
    dataset_rows = [[k, fmt(v) if not isinstance(v, (list, dict)) else json.dumps(v)[:120]]
                    for k, v in metrics.get("dataset", {}).items()]
    pose_rows = _final_pose_rows(ests)
    lm_header, lm_rows = _landmark_rows(ests)
    notes = metrics.get("notes", [])
    plots = metrics.get("plots", [])

    md = [f"# {title}", "", "## Estimators", "", _md_table(header, rows), ""]
    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    md += ["## Dataset", "", _md_table(["field", "value"], dataset_rows), ""]
    if pose_rows:
        md += ["## Final poses", "", _md_table(["estimator", "final pose"], pose_rows), ""]
    if lm_rows:
        md += ["## Final landmark estimates", "", _md_table(lm_header, lm_rows), ""]
    if plots:
        md += ["## Plots", ""]
        for p in plots:
            if p.get("kind") == "link":
                md += [f"- [{p['file']}]({p['file']}): {p['caption']}", ""]
            else:
                md += [f"![{p['caption']}]({p['file']})", "", f"*{p['caption']}*", ""]
    md_path = run_dir / "report.md"
    md_path.write_text("\n".join(md))

    parts = [f"<h1>{html.escape(title)}</h1>", "<h2>Estimators</h2>", _html_table(header, rows)]
    if notes:
        parts += ["<h2>Notes</h2><ul>"] + [f"<li>{html.escape(n)}</li>" for n in notes] + ["</ul>"]
    parts += ["<h2>Dataset</h2>", _html_table(["field", "value"], dataset_rows)]
    if pose_rows:
        parts += ["<h2>Final poses</h2>", _html_table(["estimator", "final pose"], pose_rows)]
    if lm_rows:
        parts += ["<h2>Final landmark estimates</h2>", _html_table(lm_header, lm_rows)]
    if plots:
        parts.append("<h2>Plots</h2>")
        for p in plots:
            parts.append(_html_figure(run_dir, p))
    html_path = run_dir / "report.html"
    html_path.write_text(_html_page(title, "\n".join(parts)))
    return md_path, html_path


def _html_figure(base: Path, plot: dict[str, str]) -> str:
    cap = html.escape(plot["caption"])
    path = base / plot["file"]
    if plot.get("kind") == "link" or path.suffix.lower() != ".png":
        return f'<p><a href="{html.escape(plot["file"])}">{html.escape(plot["file"])}</a>: {cap}</p>'
    if not path.is_file():
        raise DataError(path, "plot listed in metrics.json is missing")
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<figure><img alt="{cap}" src="data:image/png;base64,{data}"><figcaption>{cap}</figcaption></figure>'


def _html_page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<meta name='viewport' content='width=device-width,initial-scale=1'>"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>{body}</body></html>")


def render_comparison(run_dirs: list[Path], out_dir: Path) -> tuple[Path, Path]:
    """Compare saved runs: one table row per (run, estimator), plus a bar chart per headline metric."""
    from matplotlib.figure import Figure

    runs = [(Path(d), load_metrics(Path(d))) for d in run_dirs]
    combined: dict[str, dict[str, Any]] = {}
    for d, m in runs:
        for name, e in m.get("estimators", {}).items():
            combined[f"{d.name} / {name}"] = e
    header, rows = estimator_table(combined)
    plots_dir = out_dir / "plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    plots: list[dict[str, str]] = []
    for metric, label in [("ate_rmse_m", "ATE RMSE [m]"), ("landmark_rmse_m", "landmark RMSE [m]"),
                          ("runtime_s", "runtime [s]")]:
        vals = [(k, e.get(metric)) for k, e in combined.items() if isinstance(e.get(metric), (int, float))]
        if not vals:
            continue
        fig = Figure(figsize=(8, 0.4 * len(vals) + 1.2))
        ax = fig.add_subplot()
        ax.barh([k for k, _ in vals], [v for _, v in vals], color="tab:blue")
        ax.set_xlabel(label)
        ax.invert_yaxis()
        fig.tight_layout()
        path = plots_dir / f"compare_{metric}.png"
        fig.savefig(path, dpi=110)
        plots.append({"file": str(path.relative_to(out_dir)), "caption": f"{label} per run and estimator"})
    summary = {
        "experiment": "comparison",
        "dataset": {"runs": [str(d) for d, _ in runs],
                    "experiments": [m.get("experiment") for _, m in runs]},
        "estimators": combined,
        "plots": plots,
    }
    (out_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
    md_path, html_path = render_run_report(out_dir, summary)
    del header, rows
    return md_path, html_path
