"""How the numba kernels use the two cores: the OpenMP wait policy, applied before numba starts.

numba's OpenMP threading layer (``factors.photometric.THREADING_LAYER_PRIORITY``) loads libgomp at the
first parallel launch, and libgomp reads ``OMP_WAIT_POLICY`` once, when it is loaded. Its default
(ACTIVE) spins at every barrier for a while before sleeping: on an idle machine that saves a wake-up,
but when another thread or process wants the core (our own frame-prefetch thread, another program) the
spinning thread takes it, and the alignment's many short parallel loops become 2-10x slower (measured:
38 ms median / 241 ms p95 per frame with one competing process vs 30 / 34 ms with PASSIVE, see
docs/rgbd_performance.md). PASSIVE threads sleep at barriers.

:func:`configure_thread_environment` sets the default; a value already in the environment wins (a user
can still choose ACTIVE). It is called by the ``slamlab`` entry point before anything imports numba
(app/cli.py) and again by :func:`factors.photometric.select_threading_layer`, before the first kernel
launch, for library users.

Thread split of the RGB-D pipeline (docs/rgbd_performance.md): the tracking thread launches the parallel
kernels (numba's threads, ``alignment.num_threads``, default all cores); the frame-prefetch thread runs
serial code only (OpenCV decoders, the serial registration and downscale kernels), so no second OpenMP
team competes with the alignment's.
"""
from __future__ import annotations

import os

OMP_WAIT_POLICY = "PASSIVE"


def configure_thread_environment() -> None:
    """Default ``OMP_WAIT_POLICY`` to PASSIVE unless set (must run before numba's first parallel launch)."""
    os.environ.setdefault("OMP_WAIT_POLICY", OMP_WAIT_POLICY)
