"""``slamlab main [JOB.yaml] --out DIR``: the main job, every family on data that needs nothing from a data root.

A job file (``configs/jobs/main.yaml``) lists parts: experiment runs (``kind: run``: a config file and ``--set``
overrides) and pose-graph solves (``kind: pgo``: one graph file, several solvers). Each part writes its own
folder under ``--out`` (``<out>/<part>``; a pose graph ``<out>/<part>/<solver>``), is timed, and a part that
fails is recorded and the others go on. The job ends with ONE index page (``<out>/index.html``): every part, its
time and a link to its report, then one headline table per dataset (runs on different data never share one,
:func:`app.core.report.dataset_sections`) and one per pose graph.

``--quick`` applies each part's ``quick_set`` overrides (and a pgo part's ``quick_max_iterations``): the same
parts, shortened, for a test of the whole job.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from pydantic import Field

from app.core.config import PathName, StrictModel
from app.core.errors import EXIT_ESTIMATOR_FAILED, SlamlabError
from app.rgbd.backend.optimise import SOLVERS

DEFAULT_JOB = Path(__file__).resolve().parent.parent.parent / "configs" / "jobs" / "main.yaml"


class RunPart(StrictModel):
    """One experiment run: ``slamlab run CONFIG --set ... --out <out>/<name>``."""

    kind: Literal["run"] = Field(description="An experiment run (slamlab run).")
    name: PathName = Field(description="Part name: its folder <out>/<name> and its row on the index page.")
    config: str = Field(description="Experiment YAML, relative to the job file's folder.")
    set: list[str] = Field(default_factory=list, description="--set overrides of the run (KEY=VALUE).")
    quick_set: list[str] = Field(default_factory=list, description="More overrides applied with --quick "
                                 "(after set): the part shortened for a test of the whole job.")


class PgoPart(StrictModel):
    """One pose graph optimised by several solvers (``slamlab pgo GRAPH --solver S`` for each)."""

    kind: Literal["pgo"] = Field(description="A pose-graph optimisation (slamlab pgo) per solver.")
    name: PathName = Field(description="Part name: its folder <out>/<name> (one sub-folder per solver).")
    graph: str = Field(description="Pose-graph file: gtsam:NAME (shipped with gtsam) or a path relative to "
                       "the job file's folder.")
    solvers: list[Literal[SOLVERS]] = Field(  # type: ignore[valid-type]
        default_factory=lambda: ["gauss-newton", "gtsam-lm"], min_length=1,
        description="Solvers run on the same graph, compared in one table.")
    quick_max_iterations: int | None = Field(None, ge=1, description="Iteration cap of every solver with "
                                             "--quick (null: the solvers' defaults).")


Part = Annotated[RunPart | PgoPart, Field(discriminator="kind")]


class MainJobConfig(StrictModel):
    """The main job: its parts, run in order."""

    parts: list[Part] = Field(min_length=1, description="Runs and pose graphs, in the order they run.")
    time_budget_s: float = Field(300.0, gt=0, description="Wall time the whole job should take [s]; a job "
                                 "that takes longer says so at the end (console and index page).")


@dataclass
class MainJobResult:
    out: Path
    index_html: Path
    parts: list = field(default_factory=list)  # app.core.report.IndexPart
    over_budget: bool = False

    @property
    def failed(self) -> list[str]:
        return [p.name for p in self.parts if p.status != "ok"]


def load_job(path: Path, only: list[str] | None = None) -> MainJobConfig:
    """The validated job file; ``only``: keep these parts (unknown names are an error naming the valid ones)."""
    from pydantic import ValidationError

    from app.core.config import format_validation_error, read_yaml
    from app.core.errors import ConfigError

    raw = read_yaml(path)
    try:
        job = MainJobConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path), frozenset({"run", "pgo"}))) from None
    names = [p.name for p in job.parts]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: key 'parts': part names must be unique, got {names}")
    if only:
        unknown = [n for n in only if n not in names]
        if unknown:
            raise ConfigError(f"--only: no part {', '.join(map(repr, unknown))} in {path} (parts: {', '.join(names)})")
        job.parts = [p for p in job.parts if p.name in only]
    return job


def _graph_file(p: PgoPart, base: Path) -> str:
    return p.graph if p.graph.startswith("gtsam:") else str(base / p.graph)


def _check_parts(job: MainJobConfig, base: Path, quick: bool) -> None:
    """Every part's config validates (with its overrides) and every graph file exists, before anything runs."""
    from app.experiment import load_config
    from app.rgbd.backend.graph import resolve_graph_path

    for p in job.parts:
        if isinstance(p, RunPart):
            load_config(base / p.config, p.set + (p.quick_set if quick else []))
        elif not resolve_graph_path(_graph_file(p, base)).is_file():
            from app.core.errors import DataError

            raise DataError(_graph_file(p, base), f"pose-graph file of part {p.name!r} not found (key 'graph', "
                            "relative to the job file's folder)")


def run_main_job(job_file: Path, out: Path, data_root: Path, force: bool = False, quick: bool = False,
                 only: list[str] | None = None, echo=print) -> MainJobResult:
    """Run every part of ``job_file`` into ``out`` and write ``out/index.html``; ``echo`` gets one line per
    part (its time) and the total."""
    from app.core.output_guard import check_output_folder, move_aside
    from app.core.report import IndexPart, render_index
    from app.runner import run_experiment

    job_file = Path(job_file)
    job = load_job(job_file, only)
    base = job_file.resolve().parent
    _check_parts(job, base, quick)
    check_output_folder(out, force)
    if out.is_dir() and any(out.iterdir()):
        echo(f"main: the earlier job folder moved aside to {move_aside(out)}")
    out.mkdir(parents=True, exist_ok=True)
    parts: list[IndexPart] = []
    t_job = time.perf_counter()
    for p in job.parts:
        t0 = time.perf_counter()
        folder = out / p.name
        if isinstance(p, RunPart):
            part = IndexPart(p.name, Path(p.config).name, 0.0, folder)
            try:
                result = run_experiment(base / p.config, p.set + (p.quick_set if quick else []), data_root,
                                        folder, command_line=["slamlab", "main", str(job_file), "--part", p.name])
                if result.failed:
                    part.status, part.error = "estimator(s) failed", ", ".join(result.failed)
            except SlamlabError as exc:
                part.status, part.error, part.folder = "failed", str(exc), None
        else:
            part = IndexPart(p.name, p.graph, 0.0, folder)
            try:
                part.solvers = _run_pgo(p, base, folder, quick)
            except SlamlabError as exc:
                part.status, part.error = "failed", str(exc)
        part.seconds = time.perf_counter() - t0
        parts.append(part)
        echo(f"main: {p.name}: {part.seconds:.1f} s ({part.status}{': ' + part.error if part.error else ''})")
    total = time.perf_counter() - t_job
    over = total > job.time_budget_s
    title = "slamlab main job" + (" (quick)" if quick else "")
    _, html = render_index(parts, out, title=title)
    echo(f"main: total {total:.1f} s (budget {job.time_budget_s:.0f} s{', EXCEEDED' if over else ''}); "
         f"index: {html}")
    return MainJobResult(out, html, parts, over)


def _run_pgo(p: PgoPart, base: Path, folder: Path, quick: bool) -> dict[str, Path]:
    """Each solver of ``p`` on the same graph (read once); solver -> its folder."""
    from app.commands.pgo import solve_to_folder
    from app.rgbd.backend.graph import read_graph, resolve_graph_path
    from app.rgbd.backend.optimise import PGOConfig

    path = resolve_graph_path(_graph_file(p, base))
    graph = read_graph(path)
    done = {}
    for solver in p.solvers:
        cfg = PGOConfig(solver=solver)
        if quick and p.quick_max_iterations is not None:
            cfg.gauss_newton.max_iterations = p.quick_max_iterations
            cfg.gtsam_lm.max_iterations = p.quick_max_iterations
        done[solver] = solve_to_folder(graph, path, cfg, folder / solver, force=False)[0]
    return done


def register(app: typer.Typer) -> None:
    @app.command("main")
    def main_(
        job_file: Annotated[Path, typer.Argument(help="Job file (parts to run).")] = DEFAULT_JOB,
        out: Annotated[Path, typer.Option("--out", help="Job folder: one sub-folder per part, index.html.")] = Path(
            "results/main"),
        force: Annotated[bool, typer.Option("--force", help="Reuse a non-empty --out (the old folder is moved "
                                            "aside, never deleted).")] = False,
        quick: Annotated[bool, typer.Option("--quick", help="Each part shortened (its quick_set overrides): a "
                                            "test of the whole job.")] = False,
        only: Annotated[Optional[list[str]], typer.Option("--only", help="Run only this part (repeatable).")] = None,
        data_root: Annotated[Optional[Path], typer.Option(
            "--data-root", help="Dataset root (the shipped main job needs none).")] = None,
    ) -> None:
        """The main job: planar, RGB-D and visual-inertial runs and a pose graph on data that needs nothing
        from a data root, timed part by part, ending with one index page linking every report."""
        from app.core.paths import resolve_data_root

        result = run_main_job(job_file, out, resolve_data_root(data_root), force=force, quick=quick, only=only,
                              echo=typer.echo)
        if result.failed:
            typer.echo(f"slamlab: part(s) not ok: {', '.join(result.failed)} (see {result.index_html})", err=True)
            raise typer.Exit(EXIT_ESTIMATOR_FAILED)
