"""Report of a sweep folder: statistics across seeds, filter - smoother differences, plots, exports.

Reads only ``index.json``, ``sweep.json`` and the finished runs' ``metrics.json``; writes into the
report folder ``report.html`` (one self-contained file from the ``sweep_report.html.j2`` template, images
embedded), ``runs.csv`` and ``runs.parquet`` (one row per run x estimator) and ``summary.csv`` (one row per
cell). The headline table fits a 1280 px window; within each (dataset, parameters) cell the best mean of every
error and time column is marked.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from app.sweep import require_sweep_extra

require_sweep_extra("the sweep report")  # pandas, pyarrow: the optional sweep dependencies
import pandas as pd  # noqa: E402 - after the check, so a missing extra is one line naming what to install

from app.core.errors import DataError
from app.core.report import (NAME_CHARS, Cell, Media, Table, estimator_type, fmt, load_metrics, media_entry,
                             render_template, shorten)

# (column, label) of the per-estimator metrics summarised in the tables, in display order; the
# first one present is the headline metric of the report
METRICS: tuple[tuple[str, str], ...] = (
    ("ate_rmse_m", "ATE RMSE [m]"),
    ("ate_rmse_aligned_m", "ATE RMSE aligned [m]"),
    ("landmark_rmse_m", "landmark RMSE [m]"),
    ("rpe_trans_rmse_m_per_s", "RPE trans [m/s]"),
    ("rpe_rot_rmse_deg_per_s", "RPE rot [deg/s]"),
    ("nees_mean", "mean NEES"),
    ("runtime_s", "runtime [s]"),
)
METRIC_LABELS = dict(METRICS)
# Estimators compared as "filter - smoother" (paired by dataset, parameters and seed): by the type of their kind
# (app.core.report.estimator_type, the rule the headline tables use), so every family's kinds take part
# (planar ekf / gtsam_*, vislam ekf_vislam / isam2 / batch / fixed_lag*, RGB-D pose_graph_* as smoothers)
FILTER, SMOOTHER = "filter", "smoother"
# besides the headline metric, the headline table shows the means of these (when present)
HEADLINE_EXTRA = ("landmark_rmse_m", "nees_mean", "runtime_s")
# box plots: the headline metric plus these, side by side in one figure
BOX_EXTRA = ("landmark_rmse_m", "nees_mean")
CONFIDENCE = 0.95
ID_COLUMNS = ("run_id", "dataset", "estimator_set", "estimator", "kind", "seed")
PLOT_DPI = 100
MAX_LINES_PER_PLOT = 12  # more lines than this are unreadable; the rest are listed in the caption
ESTIMATOR_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
                     "tab:pink", "tab:gray", "tab:olive", "tab:cyan")

# headline columns marked "best" within a (dataset, parameters) cell: the lowest mean
LOWER_IS_BETTER = frozenset(m for m, _ in METRICS if m != "nees_mean")
# plotted on a log axis: times span decades between a filter and a batch smoother; NEES spans decades too
LOG_AXIS_METRICS = frozenset({"runtime_s", "nees_mean"})


def _log_axis_if(ax: Any, metric: str, values: Any, axis: str = "y") -> None:
    """A log axis for a runtime or NEES metric whose plotted values are all > 0 (the label says so)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if metric in LOG_AXIS_METRICS and v.size and np.all(v > 0):
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")
        label = ax.get_ylabel() if axis == "y" else ax.get_xlabel()
        if "log" not in label:
            (ax.set_ylabel if axis == "y" else ax.set_xlabel)(f"{label}, log scale")


# what the report reads of every run row of index.json (app.sweep.runner writes them) and its JSON type
INDEX_RUN_KEYS: dict[str, tuple[type, ...]] = {"id": (str,), "status": (str,), "path": (str,), "dataset": (str,),
                                               "estimators": (str,), "params": (dict,),
                                               "seed": (int, type(None)), "attempts": (int,), "error": (str,)}


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DataError(path, "not found: is this a slamlab sweep folder?")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(path, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    if not isinstance(doc, dict):
        raise DataError(path, f"expected a JSON object, got {type(doc).__name__}")
    return doc


def read_index(sweep_dir: Path) -> dict[str, Any]:
    """The index.json of ``sweep_dir``, checked by :func:`check_index_shape`."""
    path = Path(sweep_dir) / "index.json"
    return check_index_shape(path, _read_json(path))


def check_index_shape(path: Path, index: dict[str, Any]) -> dict[str, Any]:
    """``index`` (the parsed index.json at ``path``) if its ``runs`` is a list of rows holding
    :data:`INDEX_RUN_KEYS` with their types and ``grid_keys`` a list of strings; else a DataError naming
    the key (a damaged or hand-edited index would otherwise fail inside the report)."""
    runs = index.get("runs")
    if not isinstance(runs, list):
        raise DataError(path, "key 'runs': missing or not a list (not a slamlab sweep index)")
    grid_keys = index.get("grid_keys", [])
    if not isinstance(grid_keys, list) or not all(isinstance(k, str) for k in grid_keys):
        raise DataError(path, "key 'grid_keys': expected a list of strings")
    for i, row in enumerate(runs):
        if not isinstance(row, dict):
            raise DataError(path, f"key 'runs.{i}': expected an object")
        for key, types in INDEX_RUN_KEYS.items():
            if key not in row:
                raise DataError(path, f"key 'runs.{i}.{key}' missing")
            if not isinstance(row[key], types) or isinstance(row[key], bool):
                raise DataError(path, f"key 'runs.{i}.{key}': {row[key]!r} has the wrong type")
    return index


def _param_columns(runs: list[dict[str, Any]], grid_keys: list[str]) -> dict[str, list[Any]]:
    """Grid values per run; a key whose values are not all numbers becomes text (e.g. '[0.01, 0.0004]')."""
    cols: dict[str, list[Any]] = {}
    for key in grid_keys:
        vals = [r["params"].get(key) for r in runs]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
        cols[key] = [float(v) for v in vals] if numeric else [json.dumps(v) for v in vals]
    return cols


def per_run_table(sweep_dir: Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """One row per (finished run, estimator): labels, grid values and every numeric metric."""
    sweep_dir = Path(sweep_dir)
    index = read_index(sweep_dir)
    grid_keys = list(index.get("grid_keys", []))
    ok_runs = [r for r in index["runs"] if r["status"] == "ok"]
    params = _param_columns(ok_runs, grid_keys)
    rows: list[dict[str, Any]] = []
    for i, r in enumerate(ok_runs):
        metrics = load_metrics(sweep_dir / r["path"])
        for name, est in metrics.get("estimators", {}).items():
            row: dict[str, Any] = {"run_id": r["id"], "dataset": r["dataset"], "estimator_set": r["estimators"],
                                   "estimator": name, "kind": str(est.get("kind", name)),
                                   "seed": r["seed"]}
            row.update({k: params[k][i] for k in grid_keys})
            for key, value in est.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    row[key] = float(value)
                elif value is None and key in METRIC_LABELS:
                    row[key] = math.nan
            rows.append(row)
    df = pd.DataFrame(rows, columns=None if rows else [*ID_COLUMNS, *grid_keys])
    return df, index


def t_interval(values: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student-t confidence interval of the mean; (nan, nan) with fewer than two values."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return math.nan, math.nan
    half = stats.t.ppf(0.5 + confidence / 2, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean() - half), float(x.mean() + half)


def summary_table(df: pd.DataFrame, grid_keys: list[str], metrics: list[str]) -> pd.DataFrame:
    """Mean / median / std / count across seeds per (dataset, estimator, parameters) cell."""
    keys = ["dataset", "estimator", *grid_keys]
    if df.empty:
        return pd.DataFrame(columns=keys)
    agg = df.groupby(keys, sort=False, dropna=False)[metrics].agg(["mean", "median", "std", "count"])
    agg.columns = [f"{m}.{s}" for m, s in agg.columns]
    return agg.reset_index()


def differences(df: pd.DataFrame, grid_keys: list[str], metric: str) -> pd.DataFrame:
    """filter - smoother of ``metric`` paired by (dataset, parameters, seed), with a t-interval."""
    cols = ["dataset", "filter", "smoother", *grid_keys, "n", "mean_diff", "ci_low", "ci_high",
            "filter_better", "metric"]
    if df.empty or metric not in df:
        return pd.DataFrame(columns=cols)
    cell = ["dataset", *grid_keys]
    keyed = df.groupby([*cell, "seed", "estimator", "kind"], sort=False, dropna=False)[metric].mean().reset_index()
    types = keyed["kind"].astype(str).map(estimator_type)
    filters = keyed[types == FILTER]
    smoothers = keyed[types == SMOOTHER]
    out: list[dict[str, Any]] = []
    for f_name in filters["estimator"].unique():
        for s_name in smoothers["estimator"].unique():
            a = filters[filters["estimator"] == f_name]
            b = smoothers[smoothers["estimator"] == s_name]
            paired = a.merge(b, on=[*cell, "seed"], suffixes=("_f", "_s"))
            if paired.empty:
                continue
            for key, grp in paired.groupby(cell, sort=False, dropna=False):
                key = key if isinstance(key, tuple) else (key,)
                d = (grp[f"{metric}_f"] - grp[f"{metric}_s"]).to_numpy(dtype=float)
                d = d[np.isfinite(d)]
                if len(d) == 0:
                    continue
                lo, hi = t_interval(d)
                out.append({**dict(zip(cell, key)), "filter": f_name, "smoother": s_name, "n": len(d),
                            "mean_diff": float(d.mean()), "ci_low": lo, "ci_high": hi,
                            "filter_better": int((d < 0).sum()), "metric": metric})
    return pd.DataFrame(out, columns=cols)


def _cell_label(row: Any, grid_keys: list[str]) -> str:
    return ", ".join(f"{k.rsplit('.', 1)[-1]}={_value_text(row[k])}" for k in grid_keys) or "all"


def _value_text(v: Any) -> str:
    return fmt(v) if isinstance(v, float) else str(v)


def _colour(names: list[str], name: str) -> str:
    return ESTIMATOR_COLOURS[names.index(name) % len(ESTIMATOR_COLOURS)]


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=PLOT_DPI, bbox_inches="tight")
    return path


def box_plot(df: pd.DataFrame, dataset: str, grid_keys: list[str], metrics: list[tuple[str, str]],
             path: Path) -> Path:
    """Boxes of each metric across seeds, one per estimator, grouped by parameter cell (one panel per metric)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    d = df[df["dataset"] == dataset]
    names = list(dict.fromkeys(d["estimator"]))
    cells = d[grid_keys].drop_duplicates() if grid_keys else pd.DataFrame(index=[0])
    panel_w = min(6.0, 1.6 + 0.55 * len(cells) * max(1, len(names)))
    fig = Figure(figsize=(min(11.0, panel_w * len(metrics)), 3.8))
    width = 0.8 / max(1, len(names))
    rotate = len(cells) > 1
    for mi, (metric, label) in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), mi + 1)
        ticks, tick_labels = [], []
        for ci, (_, cell) in enumerate(cells.iterrows()):
            sel = d
            for k in grid_keys:
                sel = sel[sel[k] == cell[k]]
            for ei, name in enumerate(names):
                vals = sel.loc[sel["estimator"] == name, metric].dropna().to_numpy()
                if len(vals) == 0:
                    continue
                pos = ci + (ei - (len(names) - 1) / 2) * width
                bp = ax.boxplot(vals, positions=[pos], widths=width * 0.9, patch_artist=True, manage_ticks=False)
                for patch in bp["boxes"]:
                    patch.set_facecolor(_colour(names, name))
                    patch.set_alpha(0.6)
            ticks.append(ci)
            tick_labels.append(_cell_label(cell, grid_keys) if grid_keys else dataset)
        ax.set_xticks(ticks, tick_labels, rotation=25 if rotate else 0, ha="right" if rotate else "center",
                      fontsize=8)
        ax.set_ylabel(label)
        _log_axis_if(ax, metric, d[metric] if metric in d else [])
        ax.grid(axis="y", alpha=0.3)
    fig.legend(handles=[Patch(facecolor=_colour(names, n), alpha=0.6, label=n) for n in names],
               loc="upper center", ncol=min(len(names), 6), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    return _save(fig, path)


def error_vs_parameter(df: pd.DataFrame, dataset: str, key: str, grid_keys: list[str], metric: str,
                       label: str, path: Path) -> tuple[Path, int]:
    """Mean of ``metric`` over seeds vs the grid key ``key`` with 95 % t-interval error bars."""
    from matplotlib.figure import Figure

    d = df[df["dataset"] == dataset]
    others = [k for k in grid_keys if k != key]
    values = list(dict.fromkeys(d[key]))
    numeric = all(isinstance(v, float) for v in values)
    if numeric:
        values = sorted(values)
    xpos = {v: (v if numeric else i) for i, v in enumerate(values)}
    fig = Figure(figsize=(7.5, 4.0))
    ax = fig.add_subplot()
    names = list(dict.fromkeys(d["estimator"]))
    groups = list(d.groupby(["estimator", *others], sort=False, dropna=False))
    for gkey, g in groups[:MAX_LINES_PER_PLOT]:
        gkey = gkey if isinstance(gkey, tuple) else (gkey,)
        name = gkey[0]
        xs, ys, lo, hi = [], [], [], []
        for v in values:
            vals = g.loc[g[key] == v, metric].to_numpy(dtype=float)
            vals = vals[np.isfinite(vals)]
            if len(vals) == 0:
                continue
            a, b = t_interval(vals)
            xs.append(xpos[v])
            ys.append(vals.mean())
            lo.append(vals.mean() - a if np.isfinite(a) else 0.0)
            hi.append(b - vals.mean() if np.isfinite(b) else 0.0)
        extra = ", ".join(f"{k.rsplit('.', 1)[-1]}={_value_text(x)}" for k, x in zip(others, gkey[1:]))
        ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, color=_colour(names, name),
                    label=name + (f" ({extra})" if extra else ""))
    if numeric:
        positive = all(v > 0 for v in values)
        if positive and max(values) / min(values) > 20:
            ax.set_xscale("log")
    else:
        ax.set_xticks(range(len(values)), [str(v) for v in values], rotation=15)
    ax.set_xlabel(key)
    ax.set_ylabel(label)
    _log_axis_if(ax, metric, d[metric] if metric in d else [])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path), max(0, len(groups) - MAX_LINES_PER_PLOT)


def difference_plot(diff: pd.DataFrame, dataset: str, grid_keys: list[str], label: str, path: Path) -> Path:
    """filter - smoother mean difference per cell with its 95 % confidence interval."""
    from matplotlib.figure import Figure

    d = diff[diff["dataset"] == dataset].reset_index(drop=True)
    fig = Figure(figsize=(7.5, 0.45 * len(d) + 1.4))
    ax = fig.add_subplot()
    ys = np.arange(len(d))
    err_lo = (d["mean_diff"] - d["ci_low"]).fillna(0.0).to_numpy()
    err_hi = (d["ci_high"] - d["mean_diff"]).fillna(0.0).to_numpy()
    ax.errorbar(d["mean_diff"], ys, xerr=[err_lo, err_hi], fmt="o", capsize=3, color="tab:blue")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(ys, [f"{r['filter']} − {r['smoother']}: {_cell_label(r, grid_keys)}" for _, r in d.iterrows()],
                  fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(f"difference of {label} (filter − smoother)")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _figure(path: Path, caption: str) -> Media:
    return media_entry(path.parent, {"file": path.name, "caption": caption})


def _ci_text(lo: float, hi: float) -> str:
    return "–" if not (np.isfinite(lo) and np.isfinite(hi)) else f"[{fmt(lo)}, {fmt(hi)}]"


def _text(v: Any, limit: int = NAME_CHARS) -> Cell:
    return shorten(_value_text(v), limit)


def _num(v: Any) -> Cell:
    return Cell(fmt(_nan_none(v)), css="num")


def _headline_table(summary: pd.DataFrame, grid_keys: list[str], primary: str, others: list[str],
                    labels: dict[str, str]) -> Table:
    """Per cell (dataset, estimator, parameters): seeds, the primary metric's mean / median / std and the other
    means; the best mean of each comparable column among the estimators of one (dataset, parameters) cell marked."""
    header = [Cell("dataset", css="text"), Cell("estimator", css="text")] + [Cell(k) for k in grid_keys]
    header += [Cell("seeds"), Cell(f"{labels[primary]} mean"), Cell("median"), Cell("std")]
    header += [Cell(f"{labels[m]} mean") for m in others]
    rows: list[list[Cell]] = []
    for _, r in summary.iterrows():
        row = [_text(r["dataset"]), _text(r["estimator"])] + [_text(r[k]) for k in grid_keys]
        row += [Cell(str(int(r[f"{primary}.count"])), css="num"), _num(r[f"{primary}.mean"]),
                _num(r[f"{primary}.median"]), _num(r[f"{primary}.std"])]
        row += [_num(r[f"{m}.mean"]) for m in others]
        rows.append(row)
    cell_keys = ["dataset", *grid_keys]
    first = 2 + len(grid_keys)  # column of "seeds"
    marked = [(first + 1, primary)] + [(first + 4 + i, m) for i, m in enumerate(others)]
    # positions (row numbers) of the estimators of each (dataset, parameters) cell
    groups = summary.reset_index(drop=True).groupby(cell_keys, sort=False, dropna=False).indices if len(summary) else {}
    for idx in groups.values():
        if len(idx) < 2:
            continue
        for col, metric in marked:
            if metric not in LOWER_IS_BETTER:
                continue
            vals = summary[f"{metric}.mean"].to_numpy(dtype=float)[idx]
            if np.isfinite(vals).sum() < 2:
                continue
            best = np.nanmin(vals)
            for i, v in zip(idx, vals):
                if v == best:
                    rows[i][col].css = "num best"
    caption = ("bold: best mean among the estimators of one dataset and parameter cell (lowest error and time); "
               "– : not measured.")
    return Table(header, rows, caption=caption, fit=True, css="headline")


def _nan_none(v: Any) -> Any:
    return None if isinstance(v, float) and not np.isfinite(v) else v


def _diff_table(diff: pd.DataFrame, grid_keys: list[str]) -> Table:
    header = [Cell("dataset", css="text"), Cell("pair", css="text")] + [Cell(k) for k in grid_keys]
    header += [Cell("n"), Cell("mean diff"), Cell(f"{CONFIDENCE:.0%} CI"), Cell("filter better")]
    rows = [[_text(r["dataset"]), _text(f"{r['filter']} − {r['smoother']}", 2 * NAME_CHARS)]
            + [_text(r[k]) for k in grid_keys]
            + [Cell(str(int(r["n"])), css="num"), _num(r["mean_diff"]), Cell(_ci_text(r["ci_low"], r["ci_high"]), css="num"),
               Cell(f"{int(r['filter_better'])}/{int(r['n'])}", css="num")]
            for _, r in diff.iterrows()]
    return Table(header, rows)


def render_sweep_report(sweep_dir: Path, out_dir: Path) -> Path:
    """Write the sweep report into ``out_dir``; returns the path of ``report.html``."""
    sweep_dir, out_dir = Path(sweep_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    df, index = per_run_table(sweep_dir)
    grid_keys = list(index.get("grid_keys", []))
    name = index.get("sweep", sweep_dir.name)
    runs = index["runs"]
    counts = {s: sum(1 for r in runs if r["status"] == s) for s in ("ok", "failed", "timeout", "pending")}

    df.to_csv(out_dir / "runs.csv", index=False)
    df.to_parquet(out_dir / "runs.parquet", index=False)
    present = [(m, lbl) for m, lbl in METRICS if m in df and df[m].notna().any()]
    metric_names = [m for m, _ in present]
    labels = dict(present)
    summary = summary_table(df, grid_keys, metric_names)
    summary.to_csv(out_dir / "summary.csv", index=False)
    primary = metric_names[0] if metric_names else None
    diff = differences(df, grid_keys, primary) if primary else pd.DataFrame()
    if not diff.empty:
        diff.to_csv(out_dir / "differences.csv", index=False)

    seeds = sorted({r["seed"] for r in runs if r.get("seed") is not None})
    context: dict[str, Any] = dict(
        title=f"Sweep report — {name}", runs_total=len(runs), counts=counts, n_seeds=len(seeds),
        datasets_text=", ".join(dict.fromkeys(r["dataset"] for r in runs)),
        estimators_text=", ".join(dict.fromkeys(df["estimator"])) if not df.empty else "–",
        params_text=", ".join(grid_keys) or "none", headline=None, differences=None, datasets=[],
        primary_label=labels.get(primary, ""), confidence_text=f"{CONFIDENCE:.0%}", failed=None,
        logs_dir=str(sweep_dir / "logs"), index_csv=str(sweep_dir / "index.csv"),
        index_csv_short=shorten(str(sweep_dir / "index.csv")).text)
    if primary is not None:
        others = [m for m in HEADLINE_EXTRA if m in metric_names and m != primary]
        context["headline"] = _headline_table(summary, grid_keys, primary, others, labels)
        context["headline_intro"] = (f"{labels[primary]} per cell (dataset, estimator, parameters) across seeds; "
                                     "the other columns are means across the same seeds.")
        if not diff.empty:
            context["differences"] = _diff_table(diff, grid_keys)
        plots_dir = out_dir / "plots"
        for i, ds in enumerate(dict.fromkeys(df["dataset"])):
            media: list[Media] = []
            box_metrics = [primary] + [x for x in BOX_EXTRA if x in metric_names and x != primary]
            p = box_plot(df, ds, grid_keys, [(m, labels[m]) for m in box_metrics], plots_dir / f"box_{i}.png")
            media.append(_figure(p, f"{', '.join(labels[m] for m in box_metrics)} on {ds}: distribution across "
                                    "seeds, one box per estimator" + (" and parameter cell" if grid_keys else "")
                                    + " (box: quartiles, line: median, whiskers: 1.5 IQR, circles: outliers)."))
            for k in grid_keys:
                if df.loc[df["dataset"] == ds, k].nunique() < 2:
                    continue
                p, dropped = error_vs_parameter(df, ds, k, grid_keys, primary, labels[primary],
                                                plots_dir / f"vs_{i}_{k}.png")
                cap = (f"{labels[primary]} on {ds} versus {k}: mean across seeds with {CONFIDENCE:.0%} t-interval "
                       "error bars, one line per estimator" + (" and value of the other parameters" if len(grid_keys) > 1 else "")
                       + (f"; {dropped} further lines omitted" if dropped else "") + ".")
                media.append(_figure(p, cap))
            if not diff.empty and (diff["dataset"] == ds).any():
                p = difference_plot(diff, ds, grid_keys, labels[primary], plots_dir / f"diff_{i}.png")
                media.append(_figure(p, f"Filter − smoother difference of {labels[primary]} on {ds}, paired by seed: "
                                        f"mean with {CONFIDENCE:.0%} t-interval; left of the black line the filter "
                                        "is more accurate."))
            sub = summary[summary["dataset"] == ds]
            header = [Cell("estimator", css="text")] + [Cell(k) for k in grid_keys]
            header += [Cell(f"{labels[m]} mean ± std") for m in metric_names]
            rows = [[_text(r["estimator"])] + [_text(r[k]) for k in grid_keys]
                    + [Cell(f"{fmt(_nan_none(r[f'{m}.mean']))} ± {fmt(_nan_none(r[f'{m}.std']))}", css="num")
                       for m in metric_names]
                    for _, r in sub.iterrows()]
            context["datasets"].append({"name": ds, "media": media, "all_metrics": Table(header, rows)})
    bad = [r for r in runs if r["status"] in ("failed", "timeout")]
    if bad:
        context["failed"] = Table([Cell("run", css="text"), Cell("status", css="text"), Cell("attempts"),
                                   Cell("error", css="text")],
                                  [[_text(r["id"]), Cell(r["status"], css="text"), Cell(str(r["attempts"]), css="num"),
                                    shorten(str(r["error"]))] for r in bad])
    html_path = out_dir / "report.html"
    html_path.write_text(render_template("sweep_report.html.j2", **context))
    return html_path
