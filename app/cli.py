"""The ``slamlab`` command line: thin entry points over the library (evo style).

Every user error (config, data, output folder) is one line on stderr and exit code 2; an estimator that
failed gives exit code 3; a run stopped by an internal error after its folder was kept, one line naming the
folder and exit code 70 (the exit codes: :mod:`app.core.errors`).
"""
from __future__ import annotations

import atexit
import importlib
import importlib.metadata
import os
import re
import sys
from pathlib import Path
from types import ModuleType
from typing import Annotated, Any, Optional

import typer
from typer.core import TyperGroup

from app.config_schema import choice_enum
from app.core.errors import EXIT_INTERRUPTED, SlamlabError
from app.core.paths import DATA_ROOT_ENV, resolve_data_root
from app.experiment import DEFAULT_FAMILY, FAMILY_CONFIGS
from factors.threads import configure_thread_environment

# the OpenMP wait policy is read once, when numba's threading layer loads libgomp: set it first
configure_thread_environment()


# Sub-command name -> the module that registers it (``register(app: typer.Typer) -> None``), imported when the
# command is first looked up: their choices come from library constants whose modules load gtsam, numba and
# OpenCV (importing them all made every call, --version and usage errors included, ~2 s slower).
LAZY_COMMANDS: dict[str, str] = {
    "render": "app.commands.render",
    "sweep": "app.commands.sweep",
    "pgo": "app.commands.pgo",
    "pyramid": "app.commands.align",
    "align": "app.commands.align",
    "data": "app.commands.data",
    "noise-estimate": "app.commands.noise",
    "main": "app.commands.main",
}

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

DataRootOpt = Annotated[
    Optional[Path],
    typer.Option("--data-root", help=f"Dataset root (default: ${DATA_ROOT_ENV} or ./data)."),
]
SetOpt = Annotated[
    Optional[list[str]],
    typer.Option("--set", help="Override a config key: --set dataset.num_steps=50 (repeatable)."),
]


def run(
    config: Annotated[Path, typer.Argument(help="Experiment YAML file.")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Run folder (default: results/<time>_<experiment>).")] = None,
    set_: SetOpt = None,
    data_root: DataRootOpt = None,
    force: Annotated[bool, typer.Option("--force", help="Reuse a non-empty --out (the old folder is moved aside).")] = False,
) -> None:
    """Run an experiment and write its run folder (config, metrics, trajectories, plots, report)."""
    from app.core.errors import DataError
    from app.runner import run_experiment

    root = resolve_data_root(data_root)
    try:
        result = run_experiment(config, set_ or [], root, out, force)
    except DataError as exc:
        if exc.path is None or Path(str(exc.path)).exists():
            raise
        hint = missing_data_hint(config, set_ or [], data_root, root, Path(str(exc.path)))
        raise SlamlabError(f"{exc} {hint}") from None
    except SlamlabError:
        raise
    except Exception as exc:
        err = internal_error(exc)
        if err is exc:
            raise
        raise err from exc
    typer.echo("\n".join(result.summary_lines))
    if result.failed:
        from app.core.errors import EXIT_ESTIMATOR_FAILED

        typer.echo(f"slamlab: {len(result.failed)} estimator(s) failed: {', '.join(result.failed)} (see "
                   f"{result.path / 'metrics.json'})", err=True)
        raise typer.Exit(EXIT_ESTIMATOR_FAILED)


def internal_error(exc: Exception) -> Exception:
    """What ``slamlab run`` raises for an exception that is neither a user error nor an estimator failure
    (a bug) once the run's folder was kept (the runner's note names it; its FAILED marker holds the
    traceback): an InternalError, one line on stderr. Without a kept folder (raised before one was made)
    ``exc`` itself, so the traceback is not lost."""
    from app.core.errors import InternalError, one_line
    from app.runner import KEPT_FOLDER_NOTE

    notes = list(getattr(exc, "__notes__", ()))
    if not any(KEPT_FOLDER_NOTE in n for n in notes):
        return exc
    err = InternalError(f"internal error (a bug, not the input; please report it): {one_line(exc)}; the "
                        f"traceback is in the kept folder's FAILED file and log.txt")
    for note in notes:
        err.add_note(note)
    return err


def missing_data_hint(config: Path, overrides: list[str], data_root_opt: Path | None, root: Path,
                      missing: Path) -> str:
    """'(key 'dataset.path' is relative to the data root /x, from $SLAMLAB_DATA; set it with ...)'."""
    import os

    from app.experiment import keys_naming_path, load_config

    try:
        keys = keys_naming_path(load_config(config, overrides), root, missing)
    except SlamlabError:
        keys = []
    origin = ("--data-root" if data_root_opt is not None else f"${DATA_ROOT_ENV}" if os.environ.get(DATA_ROOT_ENV)
              else "the default ./data")
    named = f"key {', '.join(repr(k) for k in keys)} is relative to" if keys else "data paths are relative to"
    return (f"({named} the data root {root}, from {origin}; set it with --data-root DIR or "
            f"{DATA_ROOT_ENV}=DIR)")


def report(
    run_dirs: Annotated[list[Path], typer.Argument(help="Saved run folders to compare.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the comparison report.")],
    force: Annotated[bool, typer.Option("--force")] = False,
) -> None:
    """Compare saved runs (reads their metrics.json; nothing is re-run). A sweep folder (with index.json)
    gets the sweep report: statistics across seeds, filter - smoother differences, plots, CSV/Parquet."""
    from app.core.output_guard import check_output_folder
    from app.core.report import render_comparison
    from app.core.run_folder import prepare_output_dir

    check_output_folder(out, force)
    if any((d / "index.json").is_file() for d in run_dirs):
        from app.sweep.report import render_sweep_report

        if len(run_dirs) != 1:
            raise SlamlabError("give exactly one sweep folder (a folder with index.json) to report on")
        from app.sweep.report import read_index

        read_index(run_dirs[0])  # checked before the output folder is made
        html_path = render_sweep_report(run_dirs[0], prepare_output_dir(out, "sweep_report", force=force))
        typer.echo(f"report: {html_path}")
        return
    from app.core.report import load_metrics

    for d in run_dirs:  # every input checked before the output folder is made
        if not (d / "metrics.json").is_file():
            raise SlamlabError(f"{d}: not a finished run folder (no metrics.json)")
        load_metrics(d, require_estimators=True)
    out_dir = prepare_output_dir(out, "report", force=force)
    _, html_path = render_comparison(run_dirs, out_dir)
    typer.echo(f"report: {html_path}")


def list_() -> None:
    """List experiment configs and sweep files, and, per family, the dataset and estimator kinds its schema
    accepts."""
    from app.experiment import catalogue

    files = sorted(CONFIG_DIR.glob("*.yaml"))
    sweeps = [p for p in files if is_sweep_file(p)]
    typer.echo("experiments (configs/; slamlab run FILE):")
    for p in files:
        if p not in sweeps:
            typer.echo(f"  {p.name}")
    typer.echo("sweeps (configs/; slamlab sweep FILE --out DIR):")
    for p in sweeps:
        typer.echo(f"  {p.name}")
    for family in FAMILY_CONFIGS:
        cat = catalogue(family)
        typer.echo(f"family {family}:")
        typer.echo(f"  datasets:   {', '.join(cat['datasets'])}")
        typer.echo(f"  estimators: {', '.join(cat['estimators'])}")


def is_sweep_file(path: Path) -> bool:
    """Whether ``path`` holds a sweep (its top level has the sweep file's required key ``base``, which no
    experiment config has); a file that does not read as YAML is listed with the experiments, whose
    loader names its error."""
    from app.core.config import read_yaml
    from app.core.errors import ConfigError

    try:
        raw = read_yaml(path)
    except ConfigError:
        return False
    return isinstance(raw, dict) and "base" in raw


Family = choice_enum("Family", list(FAMILY_CONFIGS))


def dump_config(
    config: Annotated[Optional[Path], typer.Argument(help="Experiment YAML (default: the built-in default).")] = None,
    family: Annotated[Optional[Family], typer.Option(
        "--family", help=f"Family of the built-in default (default: {DEFAULT_FAMILY}).")] = None,
    set_: SetOpt = None,
) -> None:
    """Print the resolved config (defaults filled in, overrides applied)."""
    from app.experiment import config_to_yaml, load_config

    if config is not None and family is not None:
        raise SlamlabError("give a config file or --family, not both (the file's 'family' key picks its family)")
    cfg = load_config(config, set_ or [], family=None if config is not None else (
        family.value if family is not None else DEFAULT_FAMILY))
    typer.echo(config_to_yaml(cfg), nl=False)


def schema(
    family: Annotated[Optional[Family], typer.Option(
        "--family", help="One family's schema (default: a schema any family's file validates against).")] = None,
    out: Annotated[Optional[Path], typer.Option(
        "--out", help="Write the schema to this file (an existing file is moved aside with --force).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out (the old file is moved "
                                        "aside, never deleted).")] = False,
) -> None:
    """Write the JSON Schema of experiment YAML files, for editors to validate and complete them
    (e.g. '# yaml-language-server: $schema=slamlab.schema.json' at the top of a YAML file)."""
    import json

    from app.experiment import experiment_json_schema

    text = json.dumps(experiment_json_schema(None if family is None else family.value), indent=2) + "\n"
    if out is None:
        typer.echo(text, nl=False)
        return
    from app.core.output_guard import prepare_output_file

    prepare_output_file(out, force=force).write_text(text)
    typer.echo(f"wrote {out}")


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"slamlab {package_version()}")
        raise typer.Exit(0)


def package_version() -> str:
    """The installed distribution's version (pyproject ``version``), read by importlib.metadata."""
    try:
        return importlib.metadata.version("slamlab")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


def _root(
    version: Annotated[bool, typer.Option("--version", is_eager=True, callback=_version_callback,
                                          help="Print the slamlab version and exit.")] = False,
) -> None:
    """slamlab: SLAM experiments from YAML — hand-written filters vs GTSAM smoothers."""


def module_commands(module: str) -> dict[str, Any]:
    """The click commands a module of app.commands registers, by name."""
    sub = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    importlib.import_module(module).register(sub)
    return dict(typer.main.get_group(sub).commands)


class LazyCommandGroup(TyperGroup):
    """The root command group: lists every command, imports a LAZY_COMMANDS module on first look-up (all of
    them for an unknown name, so that typer's "Did you mean" sees every command)."""

    def list_commands(self, ctx: Any) -> list[str]:
        names = list(super().list_commands(ctx))
        return names + [n for n in LAZY_COMMANDS if n not in names]

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:  # typer then exits with 130 silently: say so, and where the run went
            _interrupted(exc)
            raise

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        if cmd_name not in self.commands:
            wanted = [LAZY_COMMANDS[cmd_name]] if cmd_name in LAZY_COMMANDS else list(LAZY_COMMANDS.values())
            for module in dict.fromkeys(wanted):
                for name, command in module_commands(module).items():
                    self.commands.setdefault(name, command)
        return super().get_command(ctx, cmd_name)


def make_app() -> typer.Typer:
    """A fresh CLI app: the core commands, and the LAZY_COMMANDS imported when used (no global state)."""
    app = typer.Typer(
        cls=LazyCommandGroup,
        add_completion=False,
        # a bare `slamlab` is a usage error ("Missing command.", exit 2), the same on every click version
        # (click >= 8.2 raises NoArgsIsHelpError for no_args_is_help, older click prints help and exits 0)
        no_args_is_help=False,
        pretty_exceptions_enable=False,
    )
    app.callback()(_root)
    app.command()(run)
    app.command()(report)
    app.command("list")(list_)
    app.command("dump-config")(dump_config)
    app.command()(schema)
    return app


def click_exceptions() -> ModuleType:
    """The exceptions module of the click that typer runs on: the click package for typer < 0.26, the copy
    typer vendors (``typer._click``) from 0.26 on, where click is no dependency. Every typer version
    re-exports its ``BadParameter`` from there, so this needs no version check and no ``import click``."""
    return importlib.import_module(typer.BadParameter.__module__)


def usage_error_line(exc: Any, exceptions: ModuleType) -> str:
    """One line for a click usage error: the message, the commands of a group, where to get help."""
    ctx = getattr(exc, "ctx", None)
    no_args = getattr(exceptions, "NoArgsIsHelpError", None)
    # NoArgsIsHelpError's message is the whole help text
    message = "Missing command." if no_args is not None and isinstance(exc, no_args) else exc.format_message()
    line = " ".join(str(message).split())
    # typer 0.2x adds its own "Did you mean" to click's for an unknown command
    line = re.sub(r"(Did you mean [^?]*\?)(?: \1)+", r"\1", line)
    if ctx is not None:
        hints = []
        list_commands = getattr(ctx.command, "list_commands", None)
        if callable(list_commands):
            hints.append("commands: " + ", ".join(list_commands(ctx)))
        hints.append(f"see '{ctx.command_path} --help'")
        line += f" ({'; '.join(hints)})"
    return f"slamlab: error: {line}"


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point; returns the exit code (2 for user errors: one line on stderr)."""
    exceptions = click_exceptions()
    try:
        # building the command group (typer parses every command's annotations) is inside the try, so
        # that a Ctrl-C there is "slamlab: interrupted" and 130, not a traceback
        command = typer.main.get_command(make_app())
        # standalone_mode=False: click raises usage errors instead of printing them over several lines
        # and *returns* the code of a typer.Exit(code) (and of --help, --version: 0)
        rv = command.main(args=argv, prog_name="slamlab", standalone_mode=False)
    except SlamlabError as exc:
        notes = "; ".join(getattr(exc, "__notes__", ()))  # e.g. where a failed run's folder was kept
        print(f"slamlab: error: {exc}" + (f" ({notes})" if notes else ""), file=sys.stderr)
        return int(getattr(exc, "exit_code", 2))
    except typer.Exit as exc:
        return int(exc.exit_code)
    except exceptions.UsageError as exc:
        print(usage_error_line(exc, exceptions), file=sys.stderr)
        return 2
    except exceptions.ClickException as exc:
        print(f"slamlab: error: {' '.join(exc.format_message().split())}", file=sys.stderr)
        return int(exc.exit_code)
    except typer.Abort as exc:
        if isinstance(exc.__cause__, KeyboardInterrupt):  # click turns Ctrl-C into Abort
            _interrupted(exc.__cause__)
        else:
            print("slamlab: aborted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt as exc:
        _interrupted(exc)
        return EXIT_INTERRUPTED
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


def _interrupted(exc: KeyboardInterrupt) -> None:
    """'slamlab: interrupted' on stderr, with where the interrupted run's folder was kept (its note)."""
    notes = "; ".join(getattr(exc, "__notes__", ()))
    print("slamlab: interrupted" + (f" ({notes})" if notes else ""), file=sys.stderr)


def entry() -> None:
    code = main()
    if code == EXIT_INTERRUPTED:
        exit_interrupted()
    sys.exit(code)


def exit_interrupted() -> None:
    """Leave with :data:`EXIT_INTERRUPTED` after a Ctrl-C that :func:`main` handled.

    A KeyboardInterrupt that passed through source run by ``exec`` (dataclasses' generated methods,
    scipy's module cloning: both run while a command's lazily imported modules load) sets CPython's
    process-wide "unhandled KeyboardInterrupt" flag although :func:`main` catches it; under
    ``python -m app.cli`` CPython 3.11 then re-raises SIGINT at its very end, and the caller sees death by
    SIGINT (return code -2) instead of 130, after "slamlab: interrupted" (measured: 5 of 32 Ctrl-Cs sent
    0.5-2.0 s after the start of ``run planar_sim``, load 2.4; 0 of 32 with this exit). So the exit handlers
    run here and the process ends with ``os._exit``, which that check does not follow."""
    atexit._run_exitfuncs()  # what interpreter shutdown would run first (logging.shutdown among them)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    entry()
