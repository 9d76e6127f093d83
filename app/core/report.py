"""Reports from saved metrics: ``report.md`` and a self-contained ``report.html`` (images and videos embedded).

Reports read only ``metrics.json``, ``config.yaml`` and the files ``metrics.json`` lists, so ``slamlab report``
can compare saved runs without re-running anything. Pages are built from the Jinja2 templates in
``app/core/templates`` (HTML autoescaped).

Every page starts with one headline table per dataset: the estimators side by side (filters, smoothers,
odometry) in the columns that compare them, with units in the headers and the best value of each column
marked, and under it one sentence with the plain answer: the best smoother's error against the best
filter's (:func:`verdict_sentence`). The headline table fits a 1280 px window; the detailed tables below it
scroll inside their own box.
"""
from __future__ import annotations

import base64
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from app.core.errors import DataError

# --- headline columns -------------------------------------------------------------------------------
LOWER, HIGHER, NEES = "lower", "higher", "nees"  # what "best" means in a column


@dataclass(frozen=True)
class HeadlineColumn:
    key: str          # dotted key in the flattened estimator entry
    label: str        # header text; "{unit}" is replaced by the estimators' step unit
    best: str | None  # LOWER, HIGHER, NEES (closest to the expected value) or None (not compared)
    scale: float = 1.0  # shown value = stored value * scale (fractions as percent)
    # NEES columns: the entry keys of the NEES's dof and 95 % chi-square band (nees_expectation)
    dof_key: str = "nees_dof"
    band_key: str = "nees_band_95"
    # True: a detail column, left out when the headline would otherwise hold more than HEADLINE_MAX_COLUMNS
    optional: bool = False


HEADLINE_COLUMNS = (
    HeadlineColumn("ate_rmse_m", "ATE RMSE [m]", LOWER),
    HeadlineColumn("ate_rmse_aligned_m", "ATE RMSE, SE(3)-aligned [m]", LOWER),
    HeadlineColumn("ate_yaw_aligned_rmse_m", "ATE RMSE, yaw-aligned [m]", LOWER),
    HeadlineColumn("rpe_trans_rmse_m_per_s", "RPE trans. [m/s]", LOWER),
    HeadlineColumn("rpe_rot_rmse_deg_per_s", "RPE rot. [deg/s]", LOWER),
    HeadlineColumn("landmark_rmse_m", "landmark RMSE [m]", LOWER),
    HeadlineColumn("nees_mean", "NEES mean", NEES),
    HeadlineColumn("nees_fraction_in_band", "NEES in χ² band [% of steps]", HIGHER, scale=100.0),
    # the translation and rotation blocks of a pose NEES (3 dof each: nees_block_dof, nees_block_band_95)
    HeadlineColumn("nees_position_mean", "NEES position mean", NEES, dof_key="nees_block_dof",
                   band_key="nees_block_band_95", optional=True),
    HeadlineColumn("nees_attitude_mean", "NEES attitude mean", NEES, dof_key="nees_block_dof",
                   band_key="nees_block_band_95", optional=True),
    # IMU bias estimates vs the ground truth at the end: |error| / sigma of the worst axis
    HeadlineColumn("accel_bias_error_sigmas_max", "final accel bias error [σ, worst axis]", LOWER),
    HeadlineColumn("gyro_bias_error_sigmas_max", "final gyro bias error [σ, worst axis]", LOWER),
    HeadlineColumn("step_ms.median", "step median [ms per {unit}]", LOWER),
    HeadlineColumn("step_ms.p95", "step p95 [ms per {unit}]", LOWER),
    HeadlineColumn("iteration_ms.median", "solver iteration median [ms]", LOWER),
    HeadlineColumn("finish_s", "finish [s]", LOWER),
    HeadlineColumn("runtime_s", "runtime [s]", LOWER),
)
# Value columns that fit the 1280 px window at their narrowest (headers wrapped to one word, 4-digit numbers):
# the 15 non-optional columns all filled need 1172 px of the page's 1200 px box, 17 need 1325 px (headless
# Chromium at 1280 x 900, tests/test_report_browser.py). Optional columns are shown while the count stays
# within this; their numbers are always in the all-metrics table.
HEADLINE_MAX_COLUMNS = 15
NAME_CHARS = 26       # estimator and run names longer than this are shortened in the headline (full text on hover)
VALUE_CHARS = 60      # values in the other tables longer than this are shortened (full text on hover)
METRIC_CHARS = 32     # the same in the all-metrics table (one column per estimator)
DISTINCT_FIELDS = 4   # data fields named to tell apart two datasets of the same name
LANDMARK_ROWS = 60    # landmark table: the first ids only (the trajectories folder has everything)
HIDDEN_KEYS = frozenset({"final_pose", "final_landmarks", "per_run", "step_unit"})
RUN_KEYS_SHOWN_ELSEWHERE = frozenset({"experiment", "family", "dataset", "estimators", "notes", "plots"})
VIDEO_EMBED_MAX_BYTES = 64 * 2 ** 20  # larger videos are linked (relative path) instead of embedded
# estimator type by substrings of its kind, first match wins (the families' kinds: ekf, ekf_vislam,
# ekf_dead_reckoning, gtsam_batch, gtsam_isam2_preint, pose_graph_gn, direct_vo, open3d_rgbd_odometry, ...)
TYPE_RULES = (("odometry", ("dead_reckoning", "odometry", "_vo")),
              ("filter", ("ekf", "filter", "msckf")),
              ("smoother", ("gtsam", "isam2", "batch", "fixed_lag", "pose_graph", "smoother")))
BEST_NOTE = ("bold: best in its column (lowest error and time, highest share in the χ² band, NEES closest to its "
             "expected value = the dimension of the pose or of its block, by ratio)")


def estimator_type(kind: str) -> str:
    """'filter', 'smoother', 'odometry' or 'other', from an estimator's kind."""
    k = kind.lower()
    for name, needles in TYPE_RULES:
        if any(n in k for n in needles):
            return name
    return "other"


# --- table model --------------------------------------------------------------------------------------
@dataclass
class Cell:
    text: str
    title: str | None = None   # full text on hover
    css: str = ""
    sub: tuple[str, ...] = ()  # smaller lines under the text (header units, expected values)
    full: str | None = None    # the text before shortening
    badges: tuple["Badge", ...] = ()  # warnings shown beside the text (a failed estimator, its flags)

    @property
    def md(self) -> str:
        """Markdown text: the full text (Markdown has no hover), ``|`` escaped, best values bold, badges in
        brackets."""
        t = " ".join([self.full or self.text, *self.sub, *(f"[{b.text}]" for b in self.badges)])
        t = t.replace("|", "\\|").replace("\n", " ")
        return f"**{t}**" if "best" in self.css.split() else t


@dataclass(frozen=True)
class Badge:
    text: str
    title: str = ""
    css: str = "warn"  # "warn" (a flag) or "bad" (failed)


FLAG_SUFFIX = "_flag"  # metrics.json: "<metric>_flag" (e.g. ate_flag: tracking_lost), "<metric>_flag_reason"


def estimator_badges(entry: dict[str, Any]) -> tuple[Badge, ...]:
    """What the headline shows beside an estimator's name: FAILED (status failed, the error on hover), each
    ``<metric>_flag`` (e.g. ``ate: tracking_lost``, its ``_flag_reason`` on hover) and each item of a ``flags``
    list (e.g. ``no_measurements_used``, ``gt_coverage_low``)."""
    badges = []
    if entry.get("status") == "failed":
        badges.append(Badge("FAILED", str(entry.get("error", "")), "bad"))
    for key, value in entry.items():
        if key.endswith(FLAG_SUFFIX) and isinstance(value, str) and value:
            reason = entry.get(f"{key}_reason")
            badges.append(Badge(f"{key.removesuffix(FLAG_SUFFIX)}: {value}", str(reason) if reason else ""))
    flags = entry.get("flags")
    if isinstance(flags, list):
        for f in flags:
            text = f if isinstance(f, str) else json.dumps(f, default=str)
            badges.append(Badge(shorten(text, NAME_CHARS).text, text if len(text) > NAME_CHARS else ""))
    elif isinstance(flags, dict):  # {flag: reason}
        for f, reason in flags.items():
            badges.append(Badge(str(f), "" if reason is None else str(reason)))
    return tuple(badges)


@dataclass
class Table:
    header: list[Cell]
    rows: list[list[Cell]]
    caption: str = ""
    fit: bool = False  # True: must fit the page width (headline); False: scrolls inside its own box
    css: str = ""
    id: str = ""


def fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v == 0:
            return "0"
        if abs(v) >= 1e4 or abs(v) < 1e-3:
            return f"{v:.3e}"
        return f"{v:.4g}"
    return str(v)


def shorten(text: str, limit: int = VALUE_CHARS) -> Cell:
    """A text cell, shortened to ``limit`` characters with the full text on hover; paths keep their end."""
    if len(text) <= limit:
        return Cell(text, css="text")
    if "/" in text and " " not in text:
        return Cell("…" + text[-(limit - 1):], title=text, css="text", full=text)
    return Cell(text[:limit - 1] + "…", title=text, css="text", full=text)


def value_cell(v: Any, limit: int = VALUE_CHARS) -> Cell:
    if isinstance(v, (list, dict)):
        return shorten(json.dumps(v), limit)
    if isinstance(v, str):
        return shorten(v, limit)
    return Cell(fmt(v), css="num")


def _header(*labels: str) -> list[Cell]:
    return [Cell(s, css="text" if i == 0 else "") for i, s in enumerate(labels)]


def _flatten(d: dict[str, Any], prefix: str = "", hidden: frozenset[str] = HIDDEN_KEYS) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if key in hidden:
            continue
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{key}.", hidden))
        else:
            out[key] = v
    return out


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _headline_number(v: float) -> str:
    """Four significant digits, no exponent between 1e-4 and 1e5 (narrow columns)."""
    if v == 0:
        return "0"
    if abs(v) >= 1e5 or abs(v) < 1e-4:
        return f"{v:.2e}"
    if abs(v) >= 1000:
        return f"{v:.0f}"
    return f"{v:.4g}"


# --- NEES expectations -------------------------------------------------------------------------------
NEES_BAND_MATCH_REL = 1e-9  # a band recomputed for the right dof equals the stored one to rounding
NEES_MAX_DOF = 30


def nees_expectation(entry: dict[str, Any], dataset: dict[str, Any], dof_key: str = "nees_dof",
                     band_key: str = "nees_band_95") -> tuple[int | None, list[float] | None]:
    """(expected NEES = dof, 95 % chi-square band) of an estimator, from metrics.json.

    ``nees_dof`` when the family writes it; otherwise the dof whose chi-square band over
    ``dataset.monte_carlo_runs`` runs equals the stored ``nees_band_95`` (the band is
    ``chi2.ppf(.., runs * dof) / runs``, which fixes dof). None where metrics.json holds neither.
    ``dof_key`` / ``band_key``: the keys of another NEES, e.g. ``nees_block_dof`` / ``nees_block_band_95`` of
    the position and attitude blocks.
    """
    band = entry.get(band_key)
    band = [float(b) for b in band] if isinstance(band, list) and len(band) == 2 else None
    dof = entry.get(dof_key)
    if isinstance(dof, int) and not isinstance(dof, bool):
        return dof, band
    runs = dataset.get("monte_carlo_runs")
    if band is None or not isinstance(runs, int) or runs < 1:
        return None, band
    from app.core.consistency import nees_band

    for d in range(1, NEES_MAX_DOF + 1):
        lo, hi = nees_band(d, runs)
        if math.isclose(lo, band[0], rel_tol=NEES_BAND_MATCH_REL) and math.isclose(hi, band[1], rel_tol=NEES_BAND_MATCH_REL):
            return d, band
    return None, band


# --- headline table -----------------------------------------------------------------------------------
@dataclass
class HeadlineRow:
    run: str | None          # run label (comparisons) or None (one run)
    run_title: str | None
    name: str
    entry: dict[str, Any]
    dataset: dict[str, Any]  # metrics["dataset"] of the row's run (NEES expectations)
    run_column: bool = True  # False: the headline leaves out the run column (a section of one run)


def _best_indices(values: list[float | None], rule: str, expected: list[int | None]) -> set[int]:
    scored = []
    for i, v in enumerate(values):
        if v is None:
            continue
        if rule == LOWER:
            scored.append((v, i))
        elif rule == HIGHER:
            scored.append((-v, i))
        elif rule == NEES and expected[i] and v > 0:
            scored.append((abs(math.log(v / expected[i])), i))
    if len(scored) < 2:
        return set()
    best = min(s for s, _ in scored)
    return {i for s, i in scored if s == best}


def headline_table(rows: list[HeadlineRow], label: str) -> Table:
    """Estimators side by side in the comparable columns that have a value, best of each column marked."""
    flat = [_flatten(r.entry) for r in rows]
    units = sorted({str(r.entry.get("step_unit", "frame")) for r in rows})
    columns = [c for c in HEADLINE_COLUMNS if any(_number(f.get(c.key)) is not None for f in flat)]
    left_out = [c for c in columns if c.optional] if len(columns) > HEADLINE_MAX_COLUMNS else []
    columns = [c for c in columns if c not in left_out]
    with_run = any(r.run is not None and r.run_column for r in rows)
    header = ([Cell("run", css="text")] if with_run else []) + [Cell("estimator", css="text"), Cell("type", css="text")]
    body = []
    for r, f in zip(rows, flat):
        cells = []
        if with_run:
            run = shorten(r.run or "", NAME_CHARS)
            run.title = r.run_title or run.title
            cells.append(run)
        name = shorten(r.name, NAME_CHARS)
        name.badges = estimator_badges(r.entry)
        cells.append(name)
        kind = str(r.entry.get("kind", r.name))
        cells.append(Cell(estimator_type(kind), title=f"kind: {kind}", css="text"))
        body.append(cells)
    for c in columns:
        values = [_number(f.get(c.key)) for f in flat]
        expectations = [nees_expectation(r.entry, r.dataset, c.dof_key, c.band_key) for r in rows]
        dofs = [e[0] for e in expectations]
        # step times per frame and per step are not compared with each other
        comparable = c.best is not None and not (c.key.startswith("step_ms") and len(units) > 1)
        best = _best_indices(values, c.best, dofs) if comparable else set()
        sub: list[str] = []
        if c.best == NEES:
            shown = {(d, tuple(b) if b else None) for (d, b), v in zip(expectations, values) if v is not None}
            if len({d for d, _ in shown}) == 1 and next(iter(shown))[0] is not None:
                sub.append(f"expected {next(iter(shown))[0]} (dof)")
            if len(shown) == 1 and next(iter(shown))[1] is not None:
                lo, hi = next(iter(shown))[1]
                sub.append(f"95 % band {lo:.3g}–{hi:.3g}")
        header.append(Cell(c.label.replace("{unit}", "/".join(units)), sub=tuple(sub)))
        for i, (v, cells) in enumerate(zip(values, body)):
            if v is None:
                cells.append(Cell("–", css="num"))
                continue
            title = None
            if c.best == NEES:
                d, b = expectations[i]
                title = f"expected {d if d is not None else '?'}" + (
                    f", 95 % band [{fmt(b[0])}, {fmt(b[1])}]" if b else "")
            cells.append(Cell(_headline_number(v * c.scale), title=title,
                              css="num best" if i in best else "num"))
    caption = f"{label}: {BEST_NOTE}; – : not measured."
    if left_out:
        caption += (f" Left out for width (in the all-metrics table): {', '.join(c.key for c in left_out)}.")
    if any(c.badges for row in body for c in row):
        caption += (" Badges beside a name: FAILED (no results; the error on hover) and the estimator's flags "
                    "(a metric it could not be scored on, a warning about its input; the reason on hover).")
    return Table(header, body, caption=caption, fit=True, css="headline")


# --- the plain answer under each headline: filter vs smoother ------------------------------------------
# Accuracy metrics the sentence may use, in order of preference (keys of HEADLINE_COLUMNS): the SE(3)-aligned
# ATE where the family reports it (it removes the arbitrary start frame), else the ATE RMSE as stored.
VERDICT_METRICS = ("ate_rmse_aligned_m", "ate_rmse_m")
# the smoother's and the filter's errors count as equal when their ratio is within this of 1 (0.5 %: the
# resolution of the 2-decimal ratio the sentence prints, so "1.00x" never appears outside it)
VERDICT_EQUAL_REL = 0.005
# items of a ``flags`` list that take an estimator out of the comparison: its result is not its own
# (dead reckoning passed off as a filter or smoother) or its error was not scored. A ground-truth coverage
# below the minimum (low_ground_truth_coverage) only warns (the error covers part of the run; its badge says
# so). The names of app.core.trajectory_metrics and app.core.ground_truth (tests/test_report.py checks them);
# equals_dead_reckoning is the check whose failure vislam records as no_measurements_used.
VERDICT_EXCLUDING_FLAGS = frozenset({"no_measurements_used", "equals_dead_reckoning", "tracking_lost",
                                     "alignment_failed", "no_ground_truth_matched"})
VERDICT_TYPES = ("filter", "smoother")
NO_VALUE = "no value"  # the reason given for an estimator without the metric


def _metric_flag(entry: dict[str, Any], metric: str) -> str | None:
    """The ``<prefix>_flag`` of ``entry`` that covers ``metric`` (``ate_flag`` covers ``ate_rmse_m`` and
    ``ate_rmse_aligned_m``), as the badge shows it (``ate: tracking_lost``); None if there is none."""
    for key, value in entry.items():
        if key.endswith(FLAG_SUFFIX) and isinstance(value, str) and value:
            prefix = key.removesuffix(FLAG_SUFFIX)
            if metric == prefix or metric.startswith(prefix + "_"):
                return f"{prefix}: {value}"
    return None


def _excluding_flags(entry: dict[str, Any]) -> list[str]:
    flags = entry.get("flags")
    names = list(flags) if isinstance(flags, (list, dict)) else []
    return [str(f) for f in names if str(f) in VERDICT_EXCLUDING_FLAGS]


def _not_compared(entry: dict[str, Any], metric: str) -> str | None:
    """Why ``entry`` does not compete on ``metric`` (failed, a flag on the metric, an excluding flag, no
    value), None if it does."""
    if entry.get("status") == "failed":
        return "failed"
    reasons = [r for r in [_metric_flag(entry, metric), *_excluding_flags(entry)] if r]
    if reasons:
        return ", ".join(dict.fromkeys(reasons))
    if _number(entry.get(metric)) is None:
        return NO_VALUE
    return None


def _verdict_number(v: float) -> str:
    """Three decimals from 0.1 up (``4.313`` m: millimetres), four significant digits below."""
    return f"{v:.3f}" if 0.1 <= abs(v) < 1e5 else _headline_number(v)


def verdict_sentence(rows: list[HeadlineRow]) -> str:
    """The plain answer under a dataset's headline table: the best smoother against the best filter.

    "Filter vs smoother (ATE RMSE, SE(3)-aligned): best smoother isam2 4.313 m, best filter ekf_vislam
    2.392 m; the smoother's error is 1.80x the filter's (the filter's is lower). Odometry: dead_reckoning
    15.756 m."

    - The metric: the first of VERDICT_METRICS on which at least one filter and one smoother compete, named
      with its unit (its HEADLINE_COLUMNS label).
    - Types by :func:`estimator_type`; in each type the lowest value wins (the first row on a tie).
      Estimators that failed, carry a ``<metric>_flag`` covering the metric (FLAG_SUFFIX) or an item of
      VERDICT_EXCLUDING_FLAGS in their ``flags``, or have no value, do not compete and are named
      ("not compared: ekf (failed)").
    - The ratio smoother / filter with 2 decimals; within VERDICT_EQUAL_REL of 1 the two are "within 0.5 %
      of each other".
    - "" when the rows hold no filter or no smoother. When no metric has both (data without ground truth)
      the sentence says so and names only the failed and flagged estimators. The odometry clause (every
      odometry row, on the same metric) only when there is an odometry row and a metric.
    - Rows of more than one run: each estimator is named with its run ("isam2 (run B)").
    """
    typed = [(r, estimator_type(str(r.entry.get("kind", r.name)))) for r in rows]
    if not all(any(t == want for _, t in typed) for want in VERDICT_TYPES):
        return ""
    several_runs = len({r.run for r in rows}) > 1

    def name(r: HeadlineRow) -> str:
        return f"{r.name} (run {r.run})" if several_runs and r.run is not None else r.name

    contenders = [(r, t) for r, t in typed if t in VERDICT_TYPES]
    metric = next((m for m in VERDICT_METRICS
                   if all(any(t == want and _not_compared(r.entry, m) is None for r, t in contenders)
                          for want in VERDICT_TYPES)), None)
    column = next(c for c in HEADLINE_COLUMNS if c.key == (metric or VERDICT_METRICS[-1]))
    what, _, unit = column.label.partition(" [")
    unit = unit.rstrip("]")
    excluded = [f"{name(r)} ({why})" for r, _ in contenders
                if (why := _not_compared(r.entry, column.key)) is not None and (metric or why != NO_VALUE)]
    if metric is None:  # e.g. data without ground truth: no estimator has an ATE
        text = f"Filter vs smoother: no {what} that both a filter and a smoother have"
    else:
        best = {}
        for want in VERDICT_TYPES:
            scored = [(_number(r.entry.get(metric)), i, r) for i, (r, t) in enumerate(contenders)
                      if t == want and _not_compared(r.entry, metric) is None]
            best[want] = min(scored, key=lambda s: (s[0], s[1]))
        (f_val, _, f_row), (s_val, _, s_row) = best["filter"], best["smoother"]
        text = (f"Filter vs smoother ({what}): best smoother {name(s_row)} {_verdict_number(s_val)} {unit}, "
                f"best filter {name(f_row)} {_verdict_number(f_val)} {unit}; ")
        if f_val == 0 or s_val == 0:
            text += ("both errors are 0" if f_val == s_val else
                     f"the {'filter' if f_val == 0 else 'smoother'}'s error is 0, the other's is not")
        elif abs(s_val / f_val - 1) <= VERDICT_EQUAL_REL:
            text += f"the two are within {100 * VERDICT_EQUAL_REL:g} % of each other"
        else:
            lower = "smoother" if s_val < f_val else "filter"
            text += f"the smoother's error is {s_val / f_val:.2f}x the filter's (the {lower}'s is lower)"
    if excluded:
        text += "; not compared: " + ", ".join(excluded)
    text += "."
    odometry = [r for r, t in typed if t == "odometry"]
    if odometry and metric is not None:
        parts = []
        for r in odometry:
            why = _not_compared(r.entry, column.key)
            parts.append(f"{name(r)} ({why})" if why else
                         f"{name(r)} {_verdict_number(_number(r.entry[column.key]))} {unit}")
        text += " Odometry: " + ", ".join(parts) + "."
    return text


# --- other tables -------------------------------------------------------------------------------------
def all_metrics_table(rows: list[HeadlineRow]) -> Table:
    """Every metric (rows) of every estimator (columns); the table scrolls inside its box."""
    flat = [_flatten(r.entry) for r in rows]
    keys: list[str] = []
    for f in flat:
        keys += [k for k in f if k not in keys]
    names = [f"{r.run} / {r.name}" if r.run else r.name for r in rows]
    header = [Cell("metric", css="text")] + [shorten(n, NAME_CHARS) for n in names]
    body = [[Cell(k, css="text")] + [value_cell(f.get(k), METRIC_CHARS) if k in f else Cell("", css="num")
                                      for f in flat] for k in keys]
    return Table(header, body)


def field_table(d: dict[str, Any]) -> Table | None:
    flat = _flatten(d, hidden=frozenset())
    if not flat:
        return None
    return Table(_header("field", "value"), [[Cell(k, css="text"), value_cell(v)] for k, v in flat.items()])


def final_pose_table(rows: list[HeadlineRow]) -> Table | None:
    body = []
    for r in rows:
        pose = r.entry.get("final_pose")
        if pose is not None:
            name = f"{r.run} / {r.name}" if r.run else r.name
            body.append([Cell(name, css="text"), Cell(" ".join(f"{float(v):.4f}" for v in pose), css="text")])
    return Table(_header("estimator", "final pose"), body) if body else None


def landmark_table(rows: list[HeadlineRow], limit: int = LANDMARK_ROWS) -> Table | None:
    """Final landmark estimates by id; only rows of ONE dataset (the same ids mean the same landmarks)."""
    with_lm = [r for r in rows if r.entry.get("final_landmarks")]
    if not with_lm:
        return None
    ids = sorted({int(i) for r in with_lm for i in r.entry["final_landmarks"]})
    body = []
    for i in ids[:limit]:
        row = [Cell(str(i), css="text")]
        for r in with_lm:
            lm = r.entry["final_landmarks"].get(str(i))
            row.append(Cell("–" if lm is None else ", ".join(f"{float(v):.3f}" for v in lm), css="num"))
        body.append(row)
    names = [f"{r.run} / {r.name}" if r.run else r.name for r in with_lm]
    caption = f"first {limit} of {len(ids)} landmarks" if len(ids) > limit else ""
    return Table([Cell("landmark", css="text")] + [shorten(n, NAME_CHARS) for n in names], body, caption=caption)


# --- media --------------------------------------------------------------------------------------------
@dataclass
class Media:
    kind: str     # "image", "video" or "link"
    src: str      # data URI or relative link
    file: str
    caption: str
    note: str = ""


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def media_entry(base: Path, plot: dict[str, str]) -> Media:
    """A plots entry of metrics.json (``file`` relative to ``base``, the page's folder) as an embedded image, an
    embedded video or a link.

    Videos (``.mp4``) are embedded as data URIs up to VIDEO_EMBED_MAX_BYTES so the page stays one file that
    can be moved or mailed on its own (and a comparison report in another folder needs no path back to the
    run); a larger video is linked relative to ``base`` and the caption says so.
    """
    path = base / plot["file"]
    caption = plot["caption"]
    suffix = path.suffix.lower()
    if suffix in (".png", ".mp4") and not path.is_file():
        raise DataError(path, "plot listed in metrics.json is missing")
    rel = _relative(path, base)
    if suffix == ".png":
        return Media("image", _data_uri(path, "image/png"), plot["file"], caption)
    if suffix == ".mp4":
        size = path.stat().st_size
        if size <= VIDEO_EMBED_MAX_BYTES:
            return Media("video", _data_uri(path, "video/mp4"), plot["file"], caption)
        return Media("video", rel, plot["file"], caption,
                     note=f"{size / 2 ** 20:.0f} MB video linked, not embedded: keep it beside the report")
    return Media("link", rel, plot["file"], caption)


def _relative(path: Path, start: Path) -> str:
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


# --- pages --------------------------------------------------------------------------------------------
def _env() -> Any:
    import jinja2

    return jinja2.Environment(
        loader=jinja2.PackageLoader("app.core", "templates"),
        autoescape=jinja2.select_autoescape(enabled_extensions=("html.j2",), default=False),
        undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)


def render_template(name: str, **context: Any) -> str:
    return _env().get_template(name).render(**context)


@dataclass
class Section:
    """One dataset of a report: its headline and detail tables."""
    label: str
    rows: list[HeadlineRow]
    headline: Table = field(init=False)
    all_metrics: Table = field(init=False)
    dataset: Table | None = None
    final_poses: Table | None = field(init=False)
    landmarks: Table | None = field(init=False)
    media: list[Media] = field(default_factory=list)
    note: str = ""  # which runs the section holds; what tells it apart from a section of the same name
    verdict: str = field(init=False)  # the filter-vs-smoother sentence under the headline ("" without one)

    def __post_init__(self) -> None:
        self.headline = headline_table(self.rows, self.label)
        self.verdict = verdict_sentence(self.rows)
        self.all_metrics = all_metrics_table(self.rows)
        self.final_poses = final_pose_table(self.rows)
        self.landmarks = landmark_table(self.rows)


def read_config(run_dir: Path) -> dict[str, Any] | None:
    """The run's resolved ``config.yaml`` as a dict, None if the folder has none."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        return None
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DataError(path, f"invalid YAML: {exc}") from None
    return raw if isinstance(raw, dict) else None


def dataset_label(metrics: dict[str, Any], config: dict[str, Any] | None) -> str:
    """A short human name of the data a run used: name or kind, and the simulator seed(s)."""
    ds = metrics.get("dataset", {}) or {}
    name = str(ds.get("name") or ds.get("kind") or metrics.get("experiment", "?"))
    cfg_kind = ((config or {}).get("dataset") or {}).get("kind")
    parts = [f"{cfg_kind}: {name}" if cfg_kind and cfg_kind not in name else name]
    seeds = ds.get("seeds")
    if isinstance(seeds, list) and len(seeds) > 1:
        parts.append(f"seeds {seeds[0]}–{seeds[-1]} ({len(seeds)} runs)")
    elif ds.get("seed") is not None:
        parts.append(f"seed {ds['seed']}")
    return ", ".join(parts)


# metrics.json dataset fields that describe the run rather than the data (left out of the data identity)
NOT_DATA_KEYS = frozenset({"reference_estimator"})  # planar: the smoother the others are compared with
NOT_DATA_SUBTREES = frozenset({"timing"})            # rgbd render timings


def data_identity(metrics: dict[str, Any]) -> dict[str, Any]:
    """What metrics.json says about the data a run used, as flat dotted keys: runs with equal identities saw
    the same data (same landmark ids = same landmarks). The family's own ``dataset`` record (source files,
    simulator settings and seeds, sizes, counts) without timings and NOT_DATA_KEYS; absolute paths count by
    their last component only, so a render cache inside each run folder (or the temporary folder a run was
    written in), or a data root mounted elsewhere, does not split one dataset into two."""
    out = {}
    for k, v in _flatten(metrics.get("dataset", {}) or {}, hidden=frozenset()).items():
        parts = k.split(".")
        if k in NOT_DATA_KEYS or NOT_DATA_SUBTREES & set(parts[:-1]):
            continue
        out[k] = Path(v).name if isinstance(v, str) and v.startswith("/") else v
    out["family"] = metrics.get("family")
    return out


def dataset_key(metrics: dict[str, Any]) -> str:
    return json.dumps(data_identity(metrics), sort_keys=True, default=str)


# the sections of a metrics.json the reports read, and the JSON type each must have (a hand-edited or
# foreign file of another shape would otherwise fail deep inside the report with an AttributeError)
METRICS_SECTION_TYPES: dict[str, tuple[type, ...]] = {"estimators": (dict,), "dataset": (dict, type(None)),
                                                      "plots": (list,), "notes": (list,)}
_JSON_TYPE_NAMES = {dict: "an object", list: "a list", str: "a string", int: "a number", float: "a number",
                    bool: "a boolean", type(None): "null"}


def _json_type(value: Any) -> str:
    return _JSON_TYPE_NAMES.get(type(value), type(value).__name__)


def check_metrics_shape(path: Path, doc: Any, require_estimators: bool = False) -> dict[str, Any]:
    """``doc`` (the parsed ``path``) if it has the shape of a run's metrics.json: an object whose sections
    (:data:`METRICS_SECTION_TYPES`) have their types, every estimator entry and plot an object; else a
    DataError naming the file and the key. ``require_estimators``: the file must hold ``estimators`` (a
    run folder's; a pose-graph solve's metrics.json has none)."""
    if not isinstance(doc, dict):
        raise DataError(path, f"expected a JSON object (a slamlab metrics.json), got {_json_type(doc)}")
    if require_estimators and "estimators" not in doc:
        raise DataError(path, "key 'estimators' missing: not the metrics.json of a finished slamlab run")
    for key, types in METRICS_SECTION_TYPES.items():
        if key in doc and not isinstance(doc[key], types):
            wanted = " or ".join(_JSON_TYPE_NAMES[t] for t in types)
            raise DataError(path, f"key '{key}': expected {wanted}, got {_json_type(doc[key])}")
    for name, entry in doc.get("estimators", {}).items():
        if not isinstance(entry, dict):
            raise DataError(path, f"key 'estimators.{name}': expected an object, got {_json_type(entry)}")
    for i, plot in enumerate(doc.get("plots", [])):
        if not isinstance(plot, dict) or not isinstance(plot.get("file"), str):
            raise DataError(path, f"key 'plots.{i}': expected an object with a 'file' string")
    return doc


def load_metrics(run_dir: Path, require_estimators: bool = False) -> dict[str, Any]:
    """The metrics.json of ``run_dir``, checked by :func:`check_metrics_shape`."""
    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        raise DataError(path, "not found: is this a finished slamlab run folder?")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(path, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return check_metrics_shape(path, doc, require_estimators)


def _lead(metrics: dict[str, Any], label: str) -> str:
    ests = metrics.get("estimators", {})
    return (f"Experiment {metrics.get('experiment', '?')} (family {metrics.get('family', '?')}) on {label}: "
            f"{len(ests)} estimators ({', '.join(ests)}).")


def render_run_report(run_dir: Path, metrics: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` for one run folder."""
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    label = dataset_label(metrics, config)
    ds = metrics.get("dataset", {}) or {}
    rows = [HeadlineRow(None, None, name, e, ds) for name, e in metrics.get("estimators", {}).items()]
    section = Section(label, rows, dataset=field_table(ds))
    run_facts = {k: v for k, v in metrics.items() if k not in RUN_KEYS_SHOWN_ELSEWHERE}
    media = [media_entry(run_dir, p) for p in metrics.get("plots", [])]
    context = dict(title=f"slamlab report — {metrics.get('experiment', '?')}", lead=_lead(metrics, label),
                   sections=[section], notes=metrics.get("notes", []), media=media,
                   run_table=field_table(run_facts), config_diff=None)
    md_path, html_path = run_dir / "report.md", run_dir / "report.html"
    md_path.write_text(render_template("run_report.md.j2", **context))
    html_path.write_text(render_template("run_report.html.j2", **context))
    return md_path, html_path


# --- comparison ---------------------------------------------------------------------------------------
def flatten_config(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted keys of a config; lists of named dicts (estimators) keyed by name: ``estimators[ekf].kind``."""
    out: dict[str, Any] = {}
    if isinstance(cfg, dict) and cfg:
        for k, v in cfg.items():
            out.update(flatten_config(v, f"{prefix}.{k}" if prefix else str(k)))
    elif (isinstance(cfg, list) and cfg and all(isinstance(x, dict) and "name" in x for x in cfg)
          and len({x["name"] for x in cfg}) == len(cfg)):
        for x in cfg:
            rest = {k: v for k, v in x.items() if k != "name"}
            out.update(flatten_config(rest, f"{prefix}[{x['name']}]") if rest else {f"{prefix}[{x['name']}]": "present"})
    else:
        out[prefix] = cfg
    return out


class _Absent:
    """A key one config does not have (shown as "(absent)")."""

    def __repr__(self) -> str:
        return "(absent)"


ABSENT = _Absent()


def config_differences(configs: list[dict[str, Any] | None]) -> dict[str, list[Any]]:
    """Dotted keys whose values differ between the configs, with each config's value (ABSENT where absent)."""
    flat = [flatten_config(c) if c is not None else {} for c in configs]
    keys: list[str] = []
    for f in flat:
        keys += [k for k in f if k not in keys]
    diff = {}
    for k in keys:
        vals = [f.get(k, ABSENT) for f in flat]
        canonical = {"(absent)" if v is ABSENT else json.dumps(v, sort_keys=True, default=str) for v in vals}
        if len(canonical) > 1:
            diff[k] = vals
    return diff


def _run_labels(run_dirs: list[Path]) -> list[str]:
    """Folder names, with the parent prepended where two runs share a name."""
    names = [d.name for d in run_dirs]
    return [f"{d.parent.name}/{d.name}" if names.count(d.name) > 1 else d.name for d in run_dirs]


def _section_labels(firsts: list[tuple[Path, dict[str, Any], dict[str, Any] | None]]) -> list[tuple[str, str]]:
    """(label, note) of each section; sections whose labels coincide are numbered, and the note names the data
    fields that tell them apart."""
    labels = [dataset_label(m, c) for _, m, c in firsts]
    identities = [data_identity(m) for _, m, _ in firsts]
    out = []
    for i, label in enumerate(labels):
        twins = [j for j, other in enumerate(labels) if other == label]
        if len(twins) == 1:
            out.append((label, ""))
            continue
        keys = sorted({k for j in twins for k in identities[j]
                       if any(identities[t].get(k) != identities[j].get(k) for t in twins)})
        shown = ", ".join(f"{k} = {json.dumps(identities[i].get(k), default=str)}" for k in keys[:DISTINCT_FIELDS])
        more = f" and {len(keys) - DISTINCT_FIELDS} more" if len(keys) > DISTINCT_FIELDS else ""
        out.append((f"{label}, data {twins.index(i) + 1} of {len(twins)}",
                    f"Not the same data as the other {label} section(s): {shown}{more}."))
    return out


def _comparison_charts(section_index: int, rows: list[HeadlineRow], out_dir: Path) -> list[dict[str, str]]:
    from matplotlib.figure import Figure

    plots = []
    for metric, label, log in [("ate_rmse_m", "ATE RMSE [m]", False), ("landmark_rmse_m", "landmark RMSE [m]", False),
                               ("runtime_s", "runtime [s], log scale", True)]:
        vals = [(f"{r.run} / {r.name}", _number(r.entry.get(metric))) for r in rows]
        vals = [(k, v) for k, v in vals if v is not None and (v > 0 or not log)]
        if not vals:
            continue
        fig = Figure(figsize=(8, 0.4 * len(vals) + 1.2))
        ax = fig.add_subplot()
        ax.barh([k for k, _ in vals], [v for _, v in vals], color="tab:blue")
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
        ax.invert_yaxis()
        fig.tight_layout()
        path = out_dir / "plots" / f"compare_{section_index}_{metric}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plots.append({"file": path.relative_to(out_dir).as_posix(), "caption": f"{label} per run and estimator"})
    return plots


RunRecord = tuple[Path, dict[str, Any], dict[str, Any] | None]  # (run folder, metrics.json, config.yaml)


def dataset_sections(runs: list[RunRecord], labels: list[str], out_dir: Path, charts: bool = True
                     ) -> tuple[list[Section], list[dict[str, str]], dict[str, dict[str, Any]]]:
    """One :class:`Section` per dataset (runs on the same data share one; rows of different data are never
    joined): (sections, the chart plots written under ``out_dir/plots`` when ``charts``, every estimator
    entry by ``<run label> / <estimator>``)."""
    groups: dict[str, list[int]] = {}
    for i, (_, m, _) in enumerate(runs):
        groups.setdefault(dataset_key(m), []).append(i)
    section_labels = _section_labels([runs[idx[0]] for idx in groups.values()])
    sections: list[Section] = []
    plots: list[dict[str, str]] = []
    combined: dict[str, dict[str, Any]] = {}
    for si, (idx, (label, distinct)) in enumerate(zip(groups.values(), section_labels)):
        rows = []
        for i in idx:
            d, m, _ = runs[i]
            for name, e in m.get("estimators", {}).items():
                rows.append(HeadlineRow(labels[i], str(d), name, e, m.get("dataset", {}) or {},
                                        run_column=len(idx) > 1))
                combined[f"{labels[i]} / {name}"] = e
        chart_plots = _comparison_charts(si + 1, rows, out_dir) if charts else []
        plots += chart_plots
        # the dataset record of the section's first run (the others saw the same data)
        sections.append(Section(label, rows, dataset=field_table(runs[idx[0]][1].get("dataset", {}) or {}),
                                media=[media_entry(out_dir, p) for p in chart_plots],
                                note=("Runs " if len(idx) > 1 else "Run ") + ", ".join(labels[i] for i in idx)
                                + ". " + distinct))
    return sections, plots, combined


def render_comparison(run_dirs: list[Path], out_dir: Path) -> tuple[Path, Path]:
    """Compare saved runs: per dataset, one headline row per (run, estimator); what differs in the configs."""
    run_dirs = [Path(d) for d in run_dirs]
    out_dir = Path(out_dir)
    runs = [(d, load_metrics(d, require_estimators=True), read_config(d)) for d in run_dirs]
    labels = _run_labels(run_dirs)
    sections, plots, combined = dataset_sections(runs, labels, out_dir)
    diff = config_differences([c for _, _, c in runs])
    missing = [labels[i] for i, (_, _, c) in enumerate(runs) if c is None]
    diff_table = None
    if diff:
        diff_table = Table([Cell("config key", css="text")] + [shorten(n, NAME_CHARS) for n in labels],
                           [[Cell(k, css="text")] + [Cell("(absent)", css="text muted") if v is ABSENT
                                                     else value_cell(v, NAME_CHARS) for v in vals]
                            for k, vals in diff.items()],
                           caption="keys of the resolved config.yaml whose values differ between the runs")
    note = ("no config.yaml in " + ", ".join(missing)) if missing else "the runs' config.yaml files are identical"
    runs_table = Table(_header("run", "experiment", "family", "dataset", "folder"),
                       [[shorten(labels[i], NAME_CHARS), value_cell(m.get("experiment")), value_cell(m.get("family")),
                         shorten(dataset_label(m, c)), shorten(str(d.resolve()))]
                        for i, (d, m, c) in enumerate(runs)])
    summary = {
        "experiment": "comparison",
        "dataset": {"runs": [str(d) for d in run_dirs], "experiments": [m.get("experiment") for _, m, _ in runs]},
        "sections": [{"dataset": s.label, "runs": sorted({r.run for r in s.rows if r.run}), "verdict": s.verdict}
                     for s in sections],
        "config_differences": {k: [None if v is ABSENT else v for v in vals] for k, vals in diff.items()},
        "estimators": combined,
        "plots": plots,
    }
    (out_dir / "metrics.json").write_text(json.dumps(summary, indent=2, default=str))
    context = dict(title="slamlab comparison — " + ", ".join(labels),
                   lead=f"{len(runs)} runs on {len(sections)} dataset(s); rows of different datasets are never "
                        "joined. Each headline table compares the estimators of the runs on one dataset.",
                   sections=sections, config_diff=diff_table, config_diff_note=note, runs_table=runs_table,
                   notes=[], media=[])
    md_path, html_path = out_dir / "report.md", out_dir / "report.html"
    md_path.write_text(render_template("run_report.md.j2", **context))
    html_path.write_text(render_template("comparison.html.j2", **context))
    return md_path, html_path


# --- index of several runs (the main job) -------------------------------------------------------------
@dataclass
class IndexPart:
    """One part of a job shown on an index page: a run folder (``metrics.json``, ``report.html``) or a
    pose-graph solve (``pgo``: one metrics.json per solver), how long it took and whether it finished."""
    name: str
    what: str                      # what the part ran (config file, graph file)
    seconds: float
    folder: Path | None = None     # run folder / pgo folder
    status: str = "ok"             # "ok", "estimator(s) failed", "failed"
    error: str = ""
    solvers: dict[str, Path] = field(default_factory=dict)  # pgo: solver -> its folder (metrics.json)


PGO_COLUMNS = (("initial_error", "initial error (χ², GTSAM graph.error)", None),
               ("final_error", "final error (χ², GTSAM graph.error)", LOWER),
               ("iterations", "iterations", None),
               ("runtime_s", "runtime [s]", LOWER))


def pgo_table(part: IndexPart, base: Path) -> Table:
    """The solvers of one pose-graph part side by side, lowest final error and runtime marked."""
    docs = {solver: load_metrics(folder) for solver, folder in part.solvers.items()}
    header = [Cell("solver", css="text"), Cell("result", css="text")] + [Cell(label) for _, label, _ in PGO_COLUMNS]
    body = [[Cell(solver, css="text"),
             Cell("metrics.json", title=_relative(folder / "metrics.json", base), css="text")]
            for solver, folder in part.solvers.items()]
    for key, _, rule in PGO_COLUMNS:
        values = [_number(d.get(key)) for d in docs.values()]
        best = _best_indices(values, rule, [None] * len(values)) if rule else set()
        for i, (v, row) in enumerate(zip(values, body)):
            row.append(Cell("–" if v is None else _headline_number(v), css="num best" if i in best else "num"))
    graph = next(iter(docs.values()), {})
    caption = (f"{part.what}: {graph.get('poses', '?')} poses, {graph.get('edges', '?')} edges; the same graph for "
               f"every solver. {BEST_NOTE}")
    return Table(header, body, caption=caption, fit=True, css="headline")


def render_index(parts: list[IndexPart], out_dir: Path, title: str = "slamlab main job") -> tuple[Path, Path]:
    """``index.html`` / ``index.md`` in ``out_dir``: every part with its time and a link to its report, then one
    headline table per dataset over the parts' run folders (runs on different data never share a table:
    :func:`dataset_sections`) and one per pose graph."""
    out_dir = Path(out_dir)
    runs: list[RunRecord] = []
    labels: list[str] = []
    for p in parts:
        if p.folder is not None and p.status != "failed" and not p.solvers and (p.folder / "metrics.json").is_file():
            runs.append((p.folder, load_metrics(p.folder), read_config(p.folder)))
            labels.append(p.name)
    sections, _, _ = dataset_sections(runs, labels, out_dir, charts=False)
    pgo = [(p, pgo_table(p, out_dir)) for p in parts if p.solvers and p.status != "failed"]
    rows = []
    for p in parts:
        report = p.folder / "report.html" if p.folder is not None else None
        link = (_relative(report, out_dir) if report is not None and report.is_file() else
                _relative(p.folder, out_dir) if p.folder is not None and p.folder.exists() else None)
        rows.append({"name": p.name, "what": p.what, "seconds": f"{p.seconds:.1f}", "status": p.status,
                     "error": p.error, "link": link,
                     "link_text": "report.html" if link and link.endswith("report.html") else "folder"})
    total = sum(p.seconds for p in parts)
    context = dict(title=title, parts=rows, total=f"{total:.1f}", sections=sections, pgo=pgo,
                   lead=f"{len(parts)} parts in {total:.0f} s. Each headline table compares the estimators "
                        "that ran on one dataset; rows of different datasets are never joined.")
    md_path, html_path = out_dir / "index.md", out_dir / "index.html"
    md_path.write_text(render_template("index.md.j2", **context))
    html_path.write_text(render_template("index.html.j2", **context))
    return md_path, html_path
