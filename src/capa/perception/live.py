"""Keyframes cut on the fly from a stream OpenCV opens: a camera (`/dev/video0`, or its index
`0`), a network stream (`rtsp://...`, `http://...`), or a file played as a stream.

A file's keyframes (`frames.keyframes`) need the whole video for PySceneDetect; a live stream
has no end. Here each frame, shrunk to about 160 px wide, is compared with the one before by
the mean absolute change of hue, saturation and value (0-255, PySceneDetect's content score).
After at least `min_scene_len` seconds, a new scene starts where the score passes `threshold`
(27, ContentDetector's default), or where it is at least `min_content` (15) and `ratio` (3)
times the mean of the scores before it (AdaptiveDetector's rule, looking back only: a live
stream has no frames after the one in hand). A scene's keyframe is taken `min_scene_len` seconds into it (the
view has settled, and the decision comes with that little delay), then one every `every`
seconds while the scene lasts, so a camera that never cuts is still looked at.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capa.perception.frames import DETECT_WIDTH, Keyframe, MediaError, changed_share, prepare

log = logging.getLogger(__name__)
DEFAULT_THRESHOLD = 27.0


def is_stream(source: str) -> bool:
    """A URL, a device path, or a camera index: what `capa adapt` reads as a live stream."""
    return bool(re.match(r"^[a-z][a-z0-9+.-]*://", source)) or source.startswith("/dev/video") or source.isdigit()


@dataclass(frozen=True)
class LiveOptions:
    threshold: float = DEFAULT_THRESHOLD  # content score that cuts a scene whatever came before
    ratio: float = 3.0  # ... or this many times the recent mean score ...
    min_content: float = 15.0  # ... when it is at least this
    window: int = 2  # frames in the recent mean
    min_scene_len: float = 0.5  # seconds: no cut sooner; the keyframe this far into a scene
    every: float = 5.0  # seconds between keyframes of one long scene

    def __post_init__(self) -> None:
        if not (self.threshold > 0 and self.min_scene_len >= 0 and self.every > 0):
            raise MediaError("live keyframes need threshold > 0, min_scene_len >= 0, every > 0")


def open_stream(source: str) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if not capture.isOpened():
        capture.release()
        raise MediaError(f"{source}: OpenCV cannot open it as a video stream (check the URL, device or file)")
    return capture


def _score(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def live_keyframes(
    source: str, options: LiveOptions = LiveOptions(), stop: Callable[[], bool] = lambda: False
) -> Iterator[Keyframe]:
    """Keyframes as the stream plays, until it ends or `stop()`; each carries its scene's
    first frame in `scene` (the end is unknown while it plays: -1)."""
    capture = open_stream(source)
    fps = capture.get(cv2.CAP_PROP_FPS) or 25.0
    if not np.isfinite(fps) or fps <= 0 or fps > 1000:
        fps = 25.0
    settle, every = max(1, round(options.min_scene_len * fps)), max(1, round(options.every * fps))
    previous: np.ndarray | None = None
    recent: list[float] = []
    scene_start, next_key, index = 0, settle - 1, -1
    frame: np.ndarray | None = None
    try:
        while not stop():
            ok, frame = capture.read()
            if not ok:
                break
            index += 1
            small = cv2.cvtColor(
                cv2.resize(frame, (DETECT_WIDTH, max(1, frame.shape[0] * DETECT_WIDTH // frame.shape[1]))),
                cv2.COLOR_BGR2HSV,
            )
            if previous is not None:
                score = _score(small, previous)
                mean = sum(recent) / len(recent) if recent else 0.0
                cut = score > options.threshold or (score >= options.min_content and score >= options.ratio * mean)
                if cut and index - scene_start >= settle:
                    scene_start, next_key = index, index + settle - 1
                recent = (recent + [score])[-options.window :]
            previous = small
            if index == next_key:
                ok_next, following = capture.read()
                motion = changed_share(frame, following) if ok_next else 0.0
                jpeg, w, h = prepare(frame)
                yield Keyframe(Path(source), index, index / fps, jpeg, w, h, motion, (scene_start, -1))
                next_key = index + every
                if ok_next:  # the frame read for motion counts as played
                    index += 1
                    previous = cv2.cvtColor(cv2.resize(following, (small.shape[1], small.shape[0])), cv2.COLOR_BGR2HSV)
                else:
                    break
    finally:
        capture.release()
    if index < 0:
        raise MediaError(f"{source}: the stream gave no frames")
