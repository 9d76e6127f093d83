"""Every command line the README (and the docs' shell blocks) show parses with the real CLI.

The fenced ``sh`` / ``bash`` blocks of README.md and docs/*.md are read, every ``slamlab ...``,
``.venv/bin/slamlab ...`` and ``python -m app.cli ...`` line is resolved through the command tree of
``app.cli.make_app()`` and parsed by the sub-command's own parser (unknown sub-commands and options, a
missing argument, a bad choice are rejected exactly as on the command line, nothing is run), every
``configs/...`` path it names must exist, and an experiment config, main job file or sweep file given to
``run`` / ``dump-config`` / ``noise-estimate``, ``main`` or ``sweep`` goes through the loader that command
uses (with the line's ``--set`` overrides). ``make TARGET`` lines name a Makefile target. The inline code
spans of README.md and docs/experiments.md that are slamlab command lines (with arguments, no placeholders)
get the same check, and each file ``slamlab list`` names loads with its command's loader. The controls feed
wrong lines through the same extraction and checks.
"""
from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import typer

from app.cli import click_exceptions, make_app
from app.core.errors import SlamlabError

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
FENCE = re.compile(r"^```(?:sh|bash|shell)[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
# wrappers that may precede the command on a documented line: name -> {its option: arguments the option takes}
WRAPPERS = {"nice": {"-n": 1}, "env": {}, "time": {}, "/usr/bin/time": {"-v": 0}, "timeout": {}}
# the sub-commands whose positional file goes through a config loader, and the parameter naming it
CONFIG_PARAMS = {"run": "config", "dump-config": "config", "noise-estimate": "config", "main": "job_file",
                 "sweep": "sweep_file"}


@dataclass(frozen=True)
class DocLine:
    source: str  # "README.md:58"
    text: str


def shell_lines(text: str, source: str) -> list[DocLine]:
    """The command lines of the fenced shell blocks of a markdown text (continuations joined, blank and
    comment-only lines dropped), each with the file:line it starts at."""
    out: list[DocLine] = []
    for block in FENCE.finditer(text):
        first_line = text.count("\n", 0, block.start(1)) + 1
        pending, start = "", 0
        for i, raw in enumerate(block.group(1).splitlines()):
            if not pending:
                start = first_line + i
            if raw.rstrip().endswith("\\"):
                pending += raw.rstrip()[:-1] + " "
                continue
            line = (pending + raw).strip()
            pending = ""
            if line and not line.startswith("#"):
                out.append(DocLine(f"{source}:{start}", line))
    return out


def strip_wrappers(tokens: list[str]) -> list[str]:
    """Drop leading VAR=value assignments and wrappers such as ``nice -n 10`` / ``env``."""
    tokens = list(tokens)
    while tokens:
        if ENV_ASSIGNMENT.match(tokens[0]):
            tokens.pop(0)
        elif tokens[0] in WRAPPERS:
            options = WRAPPERS[tokens.pop(0)]
            while tokens and tokens[0] in options:
                n = options[tokens.pop(0)]
                del tokens[:n]
            if tokens and tokens[0].isdigit():  # timeout 120 ...
                tokens.pop(0)
        else:
            break
    return tokens


def slamlab_args(line: str) -> list[str] | None:
    """The arguments after the program of a slamlab command line, None for any other command."""
    tokens = strip_wrappers(shlex.split(line, comments=True))
    if not tokens:
        return None
    if tokens[0] == "slamlab" or tokens[0].endswith("/slamlab"):
        return tokens[1:]
    if Path(tokens[0]).name.startswith("python") and tokens[1:3] == ["-m", "app.cli"]:
        return tokens[3:]
    return None


def make_targets(line: str) -> list[str] | None:
    """The targets of a ``make ...`` line (None for any other line)."""
    tokens = strip_wrappers(shlex.split(line, comments=True))
    if not tokens or tokens[0] != "make":
        return None
    return [t for t in tokens[1:] if not t.startswith("-") and "=" not in t]


def makefile_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z0-9_.-]+)\s*:(?!=)", (REPO / "Makefile").read_text(), re.MULTILINE))


def parse_command(args: list[str]) -> tuple[str, dict[str, Any]]:
    """Resolve ``args`` through the slamlab command tree and parse them with the leaf command's parser;
    returns (sub-command name, parsed parameters). Raises click's UsageError for what the command line
    would reject."""
    exceptions = click_exceptions()
    root = typer.main.get_command(make_app())
    ctx = root.make_context("slamlab", [])
    command, rest, name = root, list(args), "slamlab"
    while hasattr(command, "commands"):  # a group: the next word names its sub-command
        if not rest or rest[0].startswith("-"):
            raise exceptions.UsageError(f"{name}: a sub-command is needed, got {rest[:1]}", ctx=ctx)
        name = rest.pop(0)
        sub = command.get_command(ctx, name)
        if sub is None:
            raise exceptions.UsageError(f"no such command {name!r}", ctx=ctx)
        command = sub
        ctx = command.make_context(name, [] if hasattr(command, "commands") else rest, parent=ctx)
    return name, ctx.params


def repo_path(p: Any) -> Path:
    path = Path(str(p))
    return path if path.is_absolute() else REPO / path


def load_with_command_loader(command: str, path: Path, overrides: list[str]) -> None:
    """Validate ``path`` with the loader ``command`` uses (raises the project's error for a bad file)."""
    if command == "main":
        from app.commands.main import load_job

        load_job(path)
    elif command == "sweep":
        from app.sweep.spec import expand

        expand(path, overrides)
    else:
        from app.experiment import load_config

        load_config(path, overrides)


def check_line(line: str) -> list[str]:
    """What is wrong with one documented command line (empty: nothing)."""
    targets = make_targets(line)
    if targets is not None:
        missing = sorted(set(targets) - makefile_targets())
        return [f"no Makefile target {t!r}" for t in missing] or ([] if targets else ["make without a target"])
    args = slamlab_args(line)
    if args is None:
        return ["not a slamlab or make command line"]
    exceptions = click_exceptions()
    try:
        command, params = parse_command(args)
    except exceptions.ClickException as exc:
        return [f"rejected by the CLI parser: {' '.join(exc.format_message().split())}"]
    problems = []
    for token in args:
        for part in token.split("="):
            if part.startswith("configs/") and not repo_path(part).exists():
                problems.append(f"{part}: no such file")
    config_param = CONFIG_PARAMS.get(command)
    config = params.get(config_param) if config_param else None
    # a shipped file (a default such as main's job file included) goes through its loader
    if config is not None and repo_path(config).resolve().is_relative_to(REPO / "configs") \
            and repo_path(config).is_file():
        try:
            load_with_command_loader(command, repo_path(config), list(params.get("set_") or []))
        except SlamlabError as exc:
            problems.append(f"{config} does not load: {exc}")
    return problems


def documented_lines(path: Path) -> list[DocLine]:
    return shell_lines(path.read_text(encoding="utf-8"), path.name if path == README else f"docs/{path.name}")


def readme_lines() -> list[DocLine]:
    return documented_lines(README)


def command_lines() -> list[DocLine]:
    """README's shell lines, and the slamlab lines of the docs' shell blocks (their other lines are set-up of
    clusters and wheels, not slamlab)."""
    lines = readme_lines()
    for doc in DOCS:
        lines += [d for d in documented_lines(doc) if slamlab_args(d.text) is not None]
    return lines


INLINE_CODE = re.compile(r"`([^`\n]+)`")
# an inline span with one of these is a synopsis or a placeholder (`run <config>`, `[--set K=V]`, `a|b`)
PLACEHOLDER = re.compile(r"[<\[|…]")
INLINE_DOCS = (README, REPO / "docs" / "experiments.md")  # the files whose prose gives commands to run


def inline_command_lines(text: str, source: str) -> list[DocLine]:
    """The inline code spans outside the fenced blocks that are slamlab command lines with arguments beyond
    the sub-command (a bare `slamlab sweep` names the command) and without placeholders."""
    out = []
    for m in INLINE_CODE.finditer(FENCE.sub(lambda b: "\n" * b.group(0).count("\n"), text)):
        span = m.group(1)
        args = slamlab_args(span) if span.count('"') % 2 == 0 and span.count("'") % 2 == 0 else None
        if args is not None and len(args) >= 2 and not PLACEHOLDER.search(span):
            out.append(DocLine(f"{source}:{text.count(chr(10), 0, m.start()) + 1}", span))
    return out


def inline_doc_lines() -> list[DocLine]:
    return [d for p in INLINE_DOCS for d in inline_command_lines(p.read_text(encoding="utf-8"),
                                                                 str(p.relative_to(REPO)))]


@pytest.mark.parametrize("doc_line", inline_doc_lines(), ids=lambda d: d.source)
def test_inline_command_parses_with_the_cli(doc_line):
    assert check_line(doc_line.text) == [], f"{doc_line.source}: {doc_line.text}"


def test_control_inline_synopsis_and_mention_are_skipped_a_wrong_span_is_not():
    text = "`slamlab sweep` needs pandas; `slamlab run <config>`;\nrun `slamlab run configs/planar_sim.yaml --nope`\n"
    [line] = inline_command_lines(text, "control.md")
    assert line == DocLine("control.md:2", "slamlab run configs/planar_sim.yaml --nope")
    assert "rejected by the CLI parser" in check_line(line.text)[0]


def test_readme_shell_blocks_hold_only_slamlab_and_make_lines():
    # guards the extraction: a line the checker does not recognise would otherwise go unchecked
    lines = readme_lines()
    assert lines, "README.md: no fenced sh block found"
    assert any(slamlab_args(d.text) is not None for d in lines)
    unrecognised = [d for d in lines if slamlab_args(d.text) is None and make_targets(d.text) is None]
    assert not unrecognised, unrecognised


@pytest.mark.parametrize("doc_line", command_lines(), ids=lambda d: d.source)
def test_documented_command_parses_with_the_cli(doc_line):
    assert check_line(doc_line.text) == [], f"{doc_line.source}: {doc_line.text}"


def first_readme_line(command: str) -> str:
    for d in readme_lines():
        args = slamlab_args(d.text)
        if args and args[0] == command:
            return d.text
    raise AssertionError(f"README.md shows no 'slamlab {command}' line")


def test_control_unknown_option_in_a_shell_block_is_rejected():
    doc = "Usage:\n\n```sh\n.venv/bin/slamlab run configs/planar_sim.yaml --no-such-option 3   # wrong\n```\n"
    [line] = shell_lines(doc, "control.md")
    assert line.source == "control.md:4"
    [problem] = check_line(line.text)
    assert "rejected by the CLI parser" in problem and "--no-such-option" in problem


def test_control_mutated_readme_lines_are_rejected():
    run_line = first_readme_line("run")
    assert check_line(run_line) == []  # the unmutated line passes
    [problem] = check_line(run_line + " --sett x=1")
    assert "--sett" in problem
    assert check_line(run_line.replace(".yaml", "_no_such_file.yaml", 1))[0].endswith("no such file")
    [problem] = check_line(run_line + " --set monte_carlo.runz=2")
    assert "does not load" in problem and "runz" in problem
    assert check_line(run_line.replace(" run ", " rnu ", 1))[0].startswith("rejected by the CLI parser")
    pgo_line = first_readme_line("pgo")
    assert check_line(pgo_line) == []
    assert "rejected by the CLI parser" in check_line(pgo_line.replace("gauss-newton", "gauss-seidel"))[0]
    sweep_line = first_readme_line("sweep")
    assert check_line(sweep_line) == []
    experiment_file = slamlab_args(run_line)[1]
    sweep_file = slamlab_args(sweep_line)[1]
    # an experiment config given where a sweep file belongs fails the sweep loader
    [problem] = check_line(sweep_line.replace(sweep_file, experiment_file, 1))
    assert "does not load" in problem and "'base'" in problem
    assert check_line("make no-such-target") == ["no Makefile target 'no-such-target'"]


def listed_files(out: str) -> dict[str, list[str]]:
    """The sections of ``slamlab list`` that name files ('experiments', 'sweeps') -> the file names."""
    sections: dict[str, list[str]] = {}
    current = None
    for line in out.splitlines():
        if not line.startswith(" "):
            current = line.split(" ", 1)[0] if "(configs/" in line else None
            if current is not None:
                sections[current] = []
        elif current is not None:
            sections[current].append(line.strip())
    return sections


def test_list_names_each_file_under_the_command_that_loads_it(capsys):
    from app.cli import main
    from app.experiment import load_config
    from app.sweep.spec import expand

    assert main(["list"]) == 0
    sections = listed_files(capsys.readouterr().out)
    assert set(sections) == {"experiments", "sweeps"}
    for name in sections["experiments"]:
        load_config(REPO / "configs" / name)
    for name in sections["sweeps"]:
        expand(REPO / "configs" / name)
    # the files README runs are listed under their command
    for d in readme_lines():
        args = slamlab_args(d.text)
        if args and args[0] in ("run", "sweep") and args[1].startswith("configs/"):
            section = "experiments" if args[0] == "run" else "sweeps"
            assert Path(args[1]).name in sections[section], (d.source, sections)


def test_running_the_readme_sweep_file_as_an_experiment_names_every_key(tmp_path, capsys):
    # the error for `slamlab run SWEEP_FILE` names each of its keys, also those spelt like a type ('set')
    from app.cli import main

    sweep_file = slamlab_args(first_readme_line("sweep"))[1]
    assert main(["run", str(REPO / sweep_file), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    for key in ("base", "set", "matrix"):
        assert f"key '{key}': unknown key" in err, err
    assert not (tmp_path / "out").exists()
    odd = tmp_path / "odd.yaml"
    odd.write_text("family: planar\nnum-steps: 5\ndataset: {kind: planar_sim, list: 3}\n")
    assert main(["run", str(odd), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "key 'num-steps': unknown key" in err and "key 'dataset.list': unknown key" in err, err
