"""Prefetching frame reader: decode frame k+1.. in a background thread while frame k is aligned.

OpenCV's ``imread`` releases the GIL, so on two cores the decoding of the next frames overlaps the
alignment of the current one instead of adding to it. :func:`prefetch` wraps any frame iterator:

- frames are delivered in order, at most ``depth`` decoded ahead (bounded memory);
- an exception raised while decoding frame k (e.g. a :class:`~app.core.errors.DataError` naming the
  bad file) is raised in the consumer after frames 0..k-1 have all been delivered: nothing decoded
  before it is lost, nothing after it is read;
- closing the generator early (``break``, an estimator that raises) stops and joins the thread.

Freed frame memory is kept for reuse (:func:`keep_freed_frame_memory`, called before the thread starts):
glibc's malloc gives every thread but the main one its own arena, whose freed top is returned to the
system once it exceeds the trim threshold, and serves blocks above the mmap threshold (128 KiB at first)
with fresh mappings; so each 0.4-1.2 MB buffer of a 640x480 frame (file bytes, inflated PNG data, decoded
image, float32 grey and depth, halved levels) allocated on the prefetch or colour-decoding thread was
faulted in page by page again on every frame: 790-840 minor page faults per TUM PNG frame with OpenCV's
decoders (2-4 ms of the reader's 17-19 ms CPU), 1040-1230 with the libdeflate ones (~6 ms of 15.5-16.5 ms);
3-5 with the memory kept (docs/rgbd_performance.md, "Reader CPU on TUM PNG").
"""
from __future__ import annotations

import ctypes
import queue
import sys
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_DONE = object()  # end-of-sequence marker in the queue
_POLL_S = 0.05  # how often a blocked producer re-checks whether the consumer has gone away


# glibc mallopt parameters (malloc.h) and the values set: blocks up to FRAME_MMAP_THRESHOLD_BYTES come from
# the heap (16 MiB: a 2048x2048 float32 image; glibc's maximum is 32 MiB), and up to FRAME_TRIM_THRESHOLD_BYTES
# of freed memory at the top of a heap stay in the process for the next frame instead of being unmapped
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
FRAME_MMAP_THRESHOLD_BYTES = 16 << 20
FRAME_TRIM_THRESHOLD_BYTES = 64 << 20


def keep_freed_frame_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse, also in threads' arenas (see the module docstring):
    ``mallopt`` of the mmap and trim thresholds, process-wide (what a ``MALLOC_MMAP_THRESHOLD_`` /
    ``MALLOC_TRIM_THRESHOLD_`` environment would set at start-up). Idempotent; True when set, False where the C
    library has no glibc ``mallopt`` (not Linux, musl), which leaves the allocator as it is."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return False
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return (mallopt(_M_MMAP_THRESHOLD, FRAME_MMAP_THRESHOLD_BYTES) == 1
            and mallopt(_M_TRIM_THRESHOLD, FRAME_TRIM_THRESHOLD_BYTES) == 1)


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def prefetch(frames: Iterable[T], depth: int = 2) -> Iterator[T]:
    """Iterate ``frames`` with up to ``depth`` items decoded ahead in a daemon thread."""
    if depth < 1:
        raise ValueError("prefetch depth must be >= 1")
    keep_freed_frame_memory()
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        it = iter(frames)
        while not stop.is_set():
            try:
                item = next(it)
            except StopIteration:
                put(_DONE)
                return
            except BaseException as exc:  # handed to the consumer, raised there in order
                put(_Failure(exc))
                return
            if not put(item):
                return

    worker = threading.Thread(target=produce, name="frame-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.exc
            yield item
    finally:
        stop.set()
        worker.join()
