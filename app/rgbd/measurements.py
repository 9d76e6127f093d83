"""What an RGB-D estimator receives, and what only evaluation receives, as two separate objects.

A loaded :class:`~app.rgbd.tum.TumSequence` carries the sequence's ground truth next to its images.
:func:`split_ground_truth` turns it into

- :class:`RgbdFrames` -- frame stamps, intrinsics and lazily decoded images (``frames``: decoded ahead in a
  prefetch thread, ``read_frame``,
  ``read_rgb``, ``read_depth``): the only input of every RGB-D estimator. It reads the images through a
  copy of the sequence whose ground truth is removed, so nothing reachable from it holds the truth;
- :class:`RgbdGroundTruth` -- ``T_w_c`` at the frames that have a ground-truth pose, for evaluation.

Estimators also accept a tuple ``(frames, K)`` or a plain iterable of frames with K given to them
(tests): :func:`frames_of` and :func:`intrinsics_of` read any of these.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from app.rgbd.reader import prefetch
from app.rgbd.tum import TumSequence

# frames decoded ahead by the prefetch thread: 2 keeps the decoder busy while a frame is aligned
# (one in the queue, one being decoded) at 2 x ~2.5 MB of 640x480 images
PREFETCH_DEPTH = 2


class RgbdFrames:
    """An RGB-D sequence without ground truth: ``len``, ``stamps_s``, ``K`` and the frame readers."""

    def __init__(self, sequence: TumSequence) -> None:
        # the images are read through a copy that holds no ground truth
        self._seq = replace(sequence, groundtruth=None)
        self.name: str = sequence.name
        self.stamps_s: np.ndarray = np.array(sequence.stamps_s, dtype=float)
        self.stamps_s.setflags(write=False)

    def __len__(self) -> int:
        return len(self.stamps_s)

    def with_registration(self, registration: Any) -> RgbdFrames:
        """The same frames with the raw depth registered to colour by ``registration`` (a
        ``DepthRegistrationConfig``) instead of the dataset's; still without ground truth."""
        return RgbdFrames(replace(self._seq, registration=registration))

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics of the colour camera (depth is registered to it)."""
        return np.array(self._seq.K, dtype=float)

    def read_rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i."""
        return self._seq.read_rgb(i)

    def read_depth(self, i: int) -> np.ndarray:
        """(H, W) float32 depth [m] of frame i in the colour camera, 0 = invalid."""
        return self._seq.read_depth(i)

    def read_frame(self, i: int) -> tuple[float, np.ndarray, np.ndarray]:
        """(stamp_s, grey float32 in [0, 1], depth_m float32) of frame i."""
        return self._seq.read_frame(i)

    def read_frame_at_level(self, i: int, level: int) -> tuple[float, np.ndarray, np.ndarray]:
        """(stamp_s, grey, depth_m) of frame i at pyramid level ``level``
        (:meth:`app.rgbd.tum.TumSequence.read_frame_at_level`)."""
        return self._seq.read_frame_at_level(i, level)

    def frames(self, color: bool = False, level: int = 0) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        """Iterate ``(stamp_s, grey or RGB uint8, depth_m)`` in order, decoded by a prefetch thread
        (:func:`app.rgbd.reader.prefetch`) up to PREFETCH_DEPTH frames ahead of the consumer; a frame
        that cannot be decoded raises its DataError after every earlier frame was delivered.
        ``level > 0``: grey and depth at that pyramid level (decoded at reduced size where possible)."""
        return prefetch(self._seq.frames(color=color, level=level), PREFETCH_DEPTH)


@dataclass(frozen=True)
class RgbdGroundTruth:
    """Ground-truth camera poses at the frames that have one (evaluation only)."""

    stamps_s: np.ndarray  # (M,) frame stamps with a ground-truth pose
    T_w_c: np.ndarray  # (M, 4, 4) camera-to-world
    first_frame: bool  # the sequence's first frame has a ground-truth pose (stamps_s[0] is it)

    def __len__(self) -> int:
        return len(self.stamps_s)


def split_ground_truth(sequence: TumSequence) -> tuple[RgbdFrames, RgbdGroundTruth]:
    """(estimator input, evaluation-only ground truth) of a loaded sequence."""
    T, ok = sequence.gt_T_w_c()
    gt = RgbdGroundTruth(np.asarray(sequence.stamps_s, dtype=float)[ok], np.asarray(T, dtype=float)[ok],
                         bool(len(ok) and ok[0]))
    return RgbdFrames(sequence), gt


def _is_frames_and_K(sequence: Any) -> bool:
    return (isinstance(sequence, tuple) and len(sequence) == 2 and not isinstance(sequence[1], tuple)
            and np.shape(sequence[1]) == (3, 3))


def intrinsics_of(sequence: Any, K: np.ndarray | None = None) -> np.ndarray:
    """K of an estimator input: a tuple ``(frames, K)``, an object with ``.K``
    (:class:`RgbdFrames`), or ``K`` given to the estimator for a plain iterable."""
    if _is_frames_and_K(sequence):
        return np.asarray(sequence[1], dtype=float)
    if hasattr(sequence, "K"):
        return np.asarray(sequence.K, dtype=float)
    if K is None:
        raise TypeError("an RGB-D estimator needs K: from the sequence (.K or a (frames, K) tuple) or its constructor")
    return np.asarray(K, dtype=float)


def frames_of(sequence: Any, color: bool = False) -> Iterable:
    """The ``(stamp_s, image, depth_m)`` frames of an estimator input (see :func:`intrinsics_of`);
    an object with ``.frames(color=...)`` decodes each frame when the iterator reaches it."""
    if _is_frames_and_K(sequence):
        return sequence[0]
    if hasattr(sequence, "frames"):
        return sequence.frames(color=color)
    return sequence
