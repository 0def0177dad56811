"""Keyframes: one per scene of a video (PySceneDetect), one per image, ready to send.

A video is decoded once for scene detection; then the middle frame of every scene is read by
seeking to it. Each keyframe is resized so its longest side is at most 672 px (what LLaVA-1.6
takes without tiling further) and JPEG-encoded at quality 85.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from capa.errors import CapaError, InputError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv"})
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".webp", ".bmp"})
MAX_SIDE = 672
JPEG_QUALITY = 85
DETECTORS = ("adaptive", "content")


class MediaError(CapaError):
    """A file that cannot be read as a video or image: corrupt, truncated, empty, other."""


@dataclass(frozen=True)
class KeyframeOptions:
    detector: str = "adaptive"  # PySceneDetect detector: adaptive (AdaptiveDetector) or content
    threshold: float | None = None  # the detector's threshold; None: PySceneDetect's default
    min_scene_len: float = 0.5  # seconds: shorter scenes merge into their neighbour
    max_frames: int = 16  # keyframes per clip at most; the longest scenes win

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise InputError(f"--detector must be one of {', '.join(DETECTORS)} (got {self.detector!r})")
        if self.min_scene_len < 0 or self.max_frames < 1:
            raise InputError("--min-scene-len must be >= 0 and --max-frames >= 1")

    def fingerprint(self) -> str:
        return f"{self.detector}:{self.threshold}:{self.min_scene_len}:{self.max_frames}"


@dataclass(frozen=True)
class Keyframe:
    source: Path
    index: int  # frame number in the video; 0 for an image
    time: float | None  # seconds; None for an image
    jpeg: bytes = field(repr=False)
    width: int
    height: int
    motion: float | None = None  # share of pixels that change in the next frame; None for images
    scene: tuple[int, int] | None = None  # first and last frame of its scene


def kind_of(path: Path) -> str | None:
    suffix = path.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        return "video"
    if suffix in IMAGE_SUFFIXES:
        return "image"
    return None


def file_hash(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def prepare(image: np.ndarray) -> tuple[bytes, int, int]:
    """Resize to at most MAX_SIDE on the longest side and JPEG-encode."""
    h, w = image.shape[:2]
    scale = MAX_SIDE / max(h, w)
    if scale < 1.0:
        image = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        h, w = image.shape[:2]
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise MediaError("could not encode the frame as JPEG")
    return buf.tobytes(), w, h


def changed_share(a: np.ndarray, b: np.ndarray, level: int = 25) -> float:
    """Share of pixels where some colour channel changes by more than `level` between two
    frames (blurred first, so sensor noise does not count as motion)."""
    diff = cv2.absdiff(cv2.GaussianBlur(a, (5, 5), 0), cv2.GaussianBlur(b, (5, 5), 0))
    return float((diff.max(axis=2) > level).mean())


def image_keyframe(path: Path) -> Keyframe:
    if path.stat().st_size == 0:
        raise MediaError(f"{path}: empty file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise MediaError(f"{path}: not a readable image (corrupt or unsupported)")
    jpeg, w, h = prepare(image)
    return Keyframe(path, 0, None, jpeg, w, h)


def _detector(options: KeyframeOptions, fps: float):
    from scenedetect import AdaptiveDetector, ContentDetector

    min_len = max(1, round(options.min_scene_len * fps))
    if options.detector == "content":
        kwargs = {} if options.threshold is None else {"threshold": options.threshold}
        return ContentDetector(min_scene_len=min_len, **kwargs)
    kwargs = {} if options.threshold is None else {"adaptive_threshold": options.threshold}
    return AdaptiveDetector(min_scene_len=min_len, **kwargs)


def scenes(path: Path, options: KeyframeOptions) -> tuple[list[tuple[int, int]], float]:
    """[(first, last)] frame numbers of each scene, and the frame rate. One decoding pass."""
    from scenedetect import SceneManager, VideoOpenFailure, open_video

    if path.stat().st_size == 0:
        raise MediaError(f"{path}: empty file")
    try:
        video = open_video(str(path), backend="opencv")
    except (VideoOpenFailure, OSError, ValueError) as err:
        raise MediaError(f"{path}: not a readable video ({str(err).strip() or 'cannot open'})") from None
    fps = float(video.frame_rate) or 25.0
    manager = SceneManager()
    manager.add_detector(_detector(options, fps))
    decoded = manager.detect_scenes(video)
    if decoded == 0:
        raise MediaError(f"{path}: no frames could be decoded (corrupt or truncated)")
    found = [(start.frame_num, end.frame_num - 1) for start, end in manager.get_scene_list(start_in_scene=True)]
    return found or [(0, decoded - 1)], fps


def _pick(spans: list[tuple[int, int]], limit: int) -> list[tuple[int, int]]:
    if len(spans) <= limit:
        return spans
    longest = sorted(range(len(spans)), key=lambda i: spans[i][1] - spans[i][0], reverse=True)[:limit]
    return [spans[i] for i in sorted(longest)]


def video_keyframes(path: Path, options: KeyframeOptions = KeyframeOptions()) -> list[Keyframe]:
    """The middle frame of each scene (at most `max_frames`, longest scenes first)."""
    spans, fps = scenes(path, options)
    capture = cv2.VideoCapture(str(path))
    out = []
    try:
        for first, last in _pick(spans, options.max_frames):
            middle = (first + last) // 2
            capture.set(cv2.CAP_PROP_POS_FRAMES, middle)
            ok, frame = capture.read()
            if not ok:
                log.warning("%s: frame %d could not be read; skipped", path, middle)
                continue
            ok_next, following = capture.read()
            motion = changed_share(frame, following) if ok_next else 0.0
            jpeg, w, h = prepare(frame)
            out.append(Keyframe(path, middle, middle / fps, jpeg, w, h, motion, (first, last)))
    finally:
        capture.release()
    if not out:
        raise MediaError(f"{path}: no keyframe could be read")
    return out


def keyframes(path: Path, options: KeyframeOptions = KeyframeOptions()) -> list[Keyframe]:
    kind = kind_of(path)
    if kind == "image":
        return [image_keyframe(path)]
    if kind == "video":
        return video_keyframes(path, options)
    raise MediaError(f"{path}: not a video or image file ({path.suffix or 'no extension'})")


def walk(paths: list[Path]) -> Iterator[Path]:
    """Media files under `paths`, sorted, skipping sidecars and hidden files."""
    for path in paths:
        if path.is_dir():
            for child in sorted(p for p in path.rglob("*") if p.is_file()):
                if not any(part.startswith(".") for part in child.relative_to(path).parts) and kind_of(child):
                    yield child
        elif path.exists():
            yield path
        else:
            raise InputError(f"no such file or folder: {path}")
