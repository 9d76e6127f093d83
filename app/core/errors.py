"""User-facing errors: the CLI prints them as one line and exits with code 2 (an :class:`EstimatorFailed`
with code 3).

Exit codes of every command: 0 success; 1 a sweep with failed or timed-out runs; 2 a user error (config,
data, arguments, output folder); 3 an estimator or solver failed on its input (numerically singular,
overflow) or diverged: ``slamlab run`` writes the run (the other estimators' results kept, the failure in
metrics.json and the report) and exits with 3; ``slamlab pgo`` writes nothing and exits with 3;
70 (``EX_SOFTWARE``) ``slamlab run`` stopped by an internal error (a bug, not the input): one line, the
traceback in the kept ``<out>.failed-<time>/FAILED``; 130 interrupted (Ctrl-C).
"""
from __future__ import annotations


class SlamlabError(Exception):
    """Base for errors caused by user input (config, data files, CLI arguments)."""


class ConfigError(SlamlabError):
    """Unknown key, wrong type, bad value or missing config file."""


class DataError(SlamlabError):
    """Malformed or missing data; the message names the file (and line where there is one)."""

    def __init__(self, path: object, message: str, line: int | None = None) -> None:
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")
        self.path = path
        self.line = line


class RunFolderError(SlamlabError):
    """The output folder exists and is not empty (and --force was not given)."""


EXIT_USER_ERROR = 2
EXIT_ESTIMATOR_FAILED = 3
EXIT_INTERRUPTED = 130
EXIT_INTERNAL_ERROR = 70  # sysexits.h EX_SOFTWARE


class EstimatorFailed(SlamlabError):
    """An estimator or solver failed on its input (a numerically singular problem, an overflow) or its result
    diverged (non-finite poses, a non-finite or negative error). The message names the estimator."""

    exit_code = EXIT_ESTIMATOR_FAILED


def one_line(exc: BaseException) -> str:
    """``Type: message`` on one line (gtsam's messages span several)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class InternalError(SlamlabError):
    """A run stopped by an exception that is no user error and no estimator failure (a bug): the message
    says what was raised, the run's kept folder holds the traceback (its FAILED marker and log.txt)."""

    exit_code = EXIT_INTERNAL_ERROR
