"""What native image decoders print while slamlab reads a file, caught instead of shown.

libpng and libjpeg inside OpenCV write their complaints about a corrupt file (``libpng error: bad adaptive
filter value``, ``Premature end of JPEG file``) straight to file descriptor 2, before slamlab's own one-line
error; OpenCV's log level does not reach them (measured with OpenCV 4.14: ``cv2.utils.logging.setLogLevel(
LOG_LEVEL_SILENT)`` leaves both lines). :func:`captured_native_stderr` points descriptor 2 at a temporary
file for the duration of the call and hands what was written back, so a reader can put it into its
:class:`~app.core.errors.DataError` (one line, naming the file) instead of the console::

    with captured_native_stderr() as native:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(path, f"cannot decode image ({native.text or 'not a PNG/JPEG?'})")

Python's own ``sys.stderr`` is flushed before and after, so nothing of slamlab's is lost or reordered.
"""
from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

# what is kept of the native messages (one line; the decoders repeat themselves)
NATIVE_TEXT_MAX_CHARS = 200


@dataclass
class NativeOutput:
    """What the native code wrote to descriptor 2, joined into one line (set when the block ends)."""

    text: str = ""


@contextmanager
def captured_native_stderr() -> Iterator[NativeOutput]:
    """Capture descriptor 2 (native code's stderr) for the block; the text is in the yielded object."""
    out = NativeOutput()
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = " ".join(tmp.read().decode("utf-8", errors="replace").split())
            out.text = text[:NATIVE_TEXT_MAX_CHARS]
