"""Strict reading of text data files: numbers as data files write them, text as UTF-8.

Python's ``float()`` and ``int()`` accept far more than a data file should hold: ``1_0`` (digit grouping),
``nan`` / ``inf`` / ``infinity``, surrounding whitespace, non-ASCII digits (``float("١")`` is 1.0) and,
for ``float``, values that overflow to infinity (``1e400``). A token like that in a data file is a typo or
a corrupt file, never a measurement, so every text loader parses with :func:`parse_float` /
:func:`parse_int` here, which accept exactly

- a float: ``[+-]digits[.digits][e[+-]digits]`` or ``[+-].digits[...]`` (ASCII digits), finite;
  ``nan`` / ``inf`` / ``-inf`` only where the caller says the format has them (``finite=False``);
- an integer: ``[+-]digits`` (ASCII).

:func:`read_text` reads a text file as UTF-8 and reports the first undecodable byte with its line.
Every error is a :class:`~app.core.errors.DataError` naming ``file:line``.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

from app.core.errors import DataError

_FLOAT = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INT = re.compile(r"[+-]?[0-9]+")
# the non-finite spellings a format may have (finite=False), case-insensitive
_NON_FINITE = {"nan": math.nan, "+nan": math.nan, "-nan": math.nan, "inf": math.inf, "+inf": math.inf,
               "-inf": -math.inf}


def strict_float(token: str, finite: bool = True) -> float:
    """``token`` as a float, or ValueError saying why it is not one (see the module docstring)."""
    if _FLOAT.fullmatch(token):
        value = float(token)
        if not math.isfinite(value):
            raise ValueError(f"{token!r} is out of the range of a double")
        return value
    if not finite and token.lower() in _NON_FINITE:
        return _NON_FINITE[token.lower()]
    if token.lower().lstrip("+-") in ("nan", "inf", "infinity"):
        raise ValueError(f"{token!r} is not finite (this format has no NaN or infinity)")
    raise ValueError(f"{token!r} is not a number")


def strict_int(token: str) -> int:
    """``token`` as an integer, or ValueError saying why it is not one."""
    if _INT.fullmatch(token):
        return int(token)
    raise ValueError(f"{token!r} is not an integer")


def parse_float(token: str, path: object, line: int | None, what: str, finite: bool = True) -> float:
    """``token`` (a field ``what`` of ``path:line``) as a float; DataError naming file, line and field."""
    try:
        return strict_float(token, finite)
    except ValueError as exc:
        raise DataError(path, f"{what}: {exc}", line) from None


def parse_int(token: str, path: object, line: int | None, what: str, minimum: int | None = None) -> int:
    """``token`` as an integer (at least ``minimum``); DataError naming file, line and field."""
    try:
        value = strict_int(token)
    except ValueError as exc:
        raise DataError(path, f"{what}: {exc}", line) from None
    if minimum is not None and value < minimum:
        raise DataError(path, f"{what}: {value} is below {minimum}", line)
    return value


def utf8_error(data: bytes, exc: UnicodeDecodeError) -> tuple[int, str]:
    """(1-based line, description) of the first byte of ``data`` that is not UTF-8."""
    line = data.count(b"\n", 0, exc.start) + 1
    return line, f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}: {exc.reason})"


def decode_utf8(data: bytes, path: object) -> str:
    """``data`` (the bytes of ``path``) as text; DataError at the line of the first non-UTF-8 byte."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line, what = utf8_error(data, exc)
        raise DataError(path, what, line) from None


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; DataError when it is missing, a folder, unreadable or not UTF-8."""
    path = Path(path)
    if path.is_dir():
        raise DataError(path, f"is a folder, not a {what}")
    if not path.is_file():
        raise DataError(path, f"{what} not found")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(path, f"cannot read: {exc.strerror or exc}") from None
    return decode_utf8(data, path)
