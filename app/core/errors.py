"""User-facing errors: the CLI prints them as one line and exits with code 2."""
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
