"""Prefetching frame reader: decode frame k+1.. in a background thread while frame k is aligned.

OpenCV's ``imread`` releases the GIL, so on two cores the decoding of the next frames overlaps the
alignment of the current one instead of adding to it. :func:`prefetch` wraps any frame iterator:

- frames are delivered in order, at most ``depth`` decoded ahead (bounded memory);
- an exception raised while decoding frame k (e.g. a :class:`~app.core.errors.DataError` naming the
  bad file) is raised in the consumer after frames 0..k-1 have all been delivered: nothing decoded
  before it is lost, nothing after it is read;
- closing the generator early (``break``, an estimator that raises) stops and joins the thread.
"""
from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_DONE = object()  # end-of-sequence marker in the queue
_POLL_S = 0.05  # how often a blocked producer re-checks whether the consumer has gone away


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def prefetch(frames: Iterable[T], depth: int = 2) -> Iterator[T]:
    """Iterate ``frames`` with up to ``depth`` items decoded ahead in a daemon thread."""
    if depth < 1:
        raise ValueError("prefetch depth must be >= 1")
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
