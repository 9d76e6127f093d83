"""What native image decoders print while slamlab reads a file, caught instead of shown.

libpng and libjpeg inside OpenCV write their complaints about a corrupt file (``libpng error: bad adaptive
filter value``, ``Premature end of JPEG file``) straight to file descriptor 2, before slamlab's own one-line
error; OpenCV's log level does not reach them (measured with OpenCV 4.14: ``cv2.utils.logging.setLogLevel(
LOG_LEVEL_SILENT)`` leaves both lines). :func:`captured_native_stderr` points descriptor 2 at a temporary
file for the duration of the call and hands what was written back, so a reader can put it into its
:class:`~app.core.errors.DataError` (one line, naming the file) instead of the console::

    with captured_native_stderr() as native:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    native.replay(drop_decoder_lines=img is None)
    if img is None:
        raise DataError(path, f"cannot decode image ({native.text or 'not a PNG/JPEG?'})")

Descriptor 2 belongs to the whole process: while one thread decodes, what other threads write to stderr
(log lines, a progress bar) lands in the capture too. :meth:`NativeOutput.replay` writes it back to the real
stderr after the block, so nothing is lost, only delayed by one decode; a lock makes captures from several
threads (the frame prefetcher and the main thread) take turns instead of nesting descriptors. Decodes that
should run at the same time (a frame's colour and depth files, app/rgbd/tum.py ``_imread_two``) therefore
share ONE capture, started and ended by one thread around the decoding threads, rather than one each.
"""
from __future__ import annotations

import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

# what is kept of the native messages (one line; the decoders repeat themselves)
NATIVE_TEXT_MAX_CHARS = 200
# how the image decoders' own lines begin (libpng, libjpeg(-turbo), OpenCV's logger): dropped from the replay
# of a failed decode, whose reason goes into slamlab's one-line error instead
DECODER_LINE_PREFIXES = ("libpng", "Premature end of JPEG", "Corrupt JPEG", "Not a JPEG", "Invalid JPEG",
                         "Bogus", "JPEG datastream", "[ WARN:", "[ERROR:")
# descriptor 2 is process-wide: one capture at a time (a lock, not data; see the module docstring)
_FD2_LOCK = threading.Lock()


@dataclass
class NativeOutput:
    """What reached descriptor 2 during the block (set when it ends): ``raw`` all of it, ``text`` the
    decoders' lines joined into one (for an error message)."""

    text: str = ""
    raw: bytes = b""

    def replay(self, drop_decoder_lines: bool = False) -> None:
        """Write what was captured back to the real stderr; without the decoders' own lines when
        ``drop_decoder_lines`` (their message is then reported by the caller's error)."""
        data = self.raw
        if drop_decoder_lines:
            data = b"".join(line for line in data.splitlines(keepends=True)
                            if not line.decode("utf-8", errors="replace").lstrip().startswith(DECODER_LINE_PREFIXES))
        if data:
            sys.stderr.flush()
            os.write(2, data)


@contextmanager
def captured_native_stderr() -> Iterator[NativeOutput]:
    """Capture descriptor 2 (native code's stderr) for the block; the text is in the yielded object."""
    out = NativeOutput()
    with _FD2_LOCK, tempfile.TemporaryFile() as tmp:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.raw = tmp.read()
            lines = out.raw.decode("utf-8", errors="replace").splitlines()
            decoder = [ln.strip() for ln in lines if ln.lstrip().startswith(DECODER_LINE_PREFIXES)]
            out.text = " ".join(" ".join(decoder or lines).split())[:NATIVE_TEXT_MAX_CHARS]
