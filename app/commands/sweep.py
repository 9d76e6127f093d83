"""``slamlab sweep SWEEP.yaml --out DIR``: run every cell of a sweep (resumable), then its report."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from app.config_schema import choice_enum
from app.sweep.executor import DaskExecutor, LocalExecutor

Executor = choice_enum("Executor", [LocalExecutor.name, DaskExecutor.name])


def register(app: typer.Typer) -> None:
    @app.command()
    def sweep(
        sweep_file: Annotated[Path, typer.Argument(help="Sweep YAML (base config + matrix).")],
        out: Annotated[Path, typer.Option("--out", help="Sweep folder; re-run the same command to resume.")],
        executor: Annotated[Executor, typer.Option(
            "--executor", help="local: a process per run; dask: a dask cluster.")] = Executor(LocalExecutor.name),
        scheduler: Annotated[Optional[str], typer.Option(
            "--scheduler", help="Dask scheduler address (tcp://host:8786); default: a LocalCluster.")] = None,
        workers: Annotated[int, typer.Option("--workers", help="Parallel runs (LocalCluster workers for dask).")] = 2,
        data_root: Annotated[Optional[Path], typer.Option(
            "--data-root", help="Shipped with every run; default: $SLAMLAB_DATA (or ./data) where the run executes.")] = None,
        set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override a key in every run (repeatable).")] = None,
        report: Annotated[bool, typer.Option("--report/--no-report", help="Write <out>/report/ afterwards.")] = True,
    ) -> None:
        """Expand a sweep into runs and execute them; finished runs are skipped, failed ones retried."""
        from app.sweep import require_sweep_extra
        from app.sweep.runner import SweepInterrupted, run_sweep

        # before any run: the report at the end and the Dask executor need the optional sweep dependencies
        require_sweep_extra("slamlab sweep", report=report, dask=executor.value == DaskExecutor.name)

        try:
            result = run_sweep(sweep_file, out, executor=executor.value, workers=workers, scheduler=scheduler,
                               data_root=data_root, overrides=set_ or [], log=lambda m: typer.echo(m, err=True))
        except SweepInterrupted as exc:
            typer.echo(f"slamlab: {exc}", err=True)
            raise typer.Exit(130) from None
        ok, failed, timeout = result.count("ok"), result.count("failed"), result.count("timeout")
        typer.echo(f"sweep: {ok} ok, {failed} failed, {timeout} timed out; index: {result.out / 'index.csv'}")
        if report and ok:
            from app.sweep.report import render_sweep_report

            html_path = render_sweep_report(result.out, result.out / "report")
            typer.echo(f"report: {html_path}")
        if failed or timeout:
            raise typer.Exit(1)
