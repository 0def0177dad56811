"""Seeded synthetic videos with known cuts, laid out as `<out>/<task>/<clip>.mp4` (RHM style).

Each task has a palette: two background colours that alternate from scene to scene (an
abrupt cut each time) and an object colour, plus a motion speed for the object. The stub
vision backend names exactly these things, so a knowledge base built from these clips
tells the tasks apart: a runnable stand-in for a labelled video dataset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capa.core.errors import InputError

# BGR colours that the stub's colour names map cleanly.
COLOURS = {
    "blue": (220, 40, 30),
    "cyan": (200, 200, 20),
    "white": (240, 240, 240),
    "green": (40, 180, 40),
    "red": (30, 30, 210),
    "yellow": (20, 220, 230),
    "purple": (160, 40, 130),
    "orange": (20, 130, 240),
    "gray": (128, 128, 128),
    "pink": (180, 100, 240),
    "black": (15, 15, 15),
}
SIDE = 90  # px: the moving square, about a tenth of a 320 x 240 frame
PALETTES = {  # task: (background A, background B, object, object speed in px/frame)
    "drinking": ("blue", "cyan", "white", 1),
    "walking": ("green", "yellow", "red", 9),
    "cleaning": ("purple", "pink", "yellow", 4),
    "sitting down": ("gray", "black", "orange", 0),
    "stairs up": ("orange", "red", "cyan", 6),
    "reaching": ("white", "gray", "blue", 3),
}


@dataclass(frozen=True)
class Clip:
    path: Path
    task: str
    cuts: list[int]  # first frame of every scene after the first
    frames: int


def _texture(rng: np.random.Generator, w: int, h: int, amplitude: int) -> np.ndarray:
    """A smooth random pattern, twice the frame width so it can pan."""
    coarse = rng.integers(-amplitude, amplitude + 1, size=(h // 16 + 2, w // 8 + 2, 3)).astype(np.float32)
    return cv2.resize(coarse, (2 * w, h), interpolation=cv2.INTER_CUBIC)


def write_clip(
    path: Path,
    task: str,
    rng: np.random.Generator,
    *,
    fps: int = 25,
    size: tuple[int, int] = (320, 240),
    scenes: int = 3,
    texture: int = 0,
) -> Clip:
    """`texture` > 0 pans a smooth random pattern of that amplitude over each scene's colour:
    frames that cost a decoder what camera footage does, unlike flat colour."""
    bg_a, bg_b, obj, speed = PALETTES[task]
    w, h = size
    path.parent.mkdir(parents=True, exist_ok=True)
    fourcc = cv2.VideoWriter_fourcc(*"mp4v")  # type: ignore[attr-defined]  # in cv2, not in its stubs
    writer = cv2.VideoWriter(str(path), fourcc, fps, size)
    if not writer.isOpened():
        raise InputError(f"cannot write video {path} (OpenCV has no mp4v encoder here?)")
    cuts, frame_no, direction = [], 0, 1
    x, y = int(rng.integers(10, w - SIDE - 10)), int(rng.integers(10, h - SIDE - 10))
    try:
        for scene in range(scenes):
            if scene:
                cuts.append(frame_no)
            background = np.empty((h, w, 3), dtype=np.float32)
            background[:] = COLOURS[bg_a if scene % 2 == 0 else bg_b]
            pattern = _texture(rng, w, h, texture) if texture else None
            length = int(rng.integers(fps, 2 * fps))  # 1-2 s per scene
            for t in range(length):
                base = background + pattern[:, t * 2 % w : t * 2 % w + w] if pattern is not None else background
                image = np.clip(base + rng.integers(0, 6, size=base.shape), 0, 255).astype(np.uint8)  # + sensor noise
                if not 0 <= x + direction * speed <= w - SIDE:
                    direction = -direction  # bounce: wrapping around would jump, a false cut
                x += direction * speed
                cv2.rectangle(image, (x, y), (x + SIDE, y + SIDE), COLOURS[obj], thickness=-1)
                writer.write(image)
                frame_no += 1
    finally:
        writer.release()
    return Clip(path, task, cuts, frame_no)


def write_still(path: Path, task: str, rng: np.random.Generator, size: tuple[int, int] = (320, 240)) -> Path:
    bg_a, _, obj, _ = PALETTES[task]
    w, h = size
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = COLOURS[bg_a]
    x, y = int(rng.integers(10, w - SIDE - 10)), int(rng.integers(10, h - SIDE - 10))
    cv2.rectangle(image, (x, y), (x + SIDE, y + SIDE), COLOURS[obj], thickness=-1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)
    return path


def write_dataset(out: Path, *, tasks: int = 4, clips: int = 3, seed: int = 0) -> list[Clip]:
    if not 1 <= tasks <= len(PALETTES):
        raise InputError(f"--tasks must be between 1 and {len(PALETTES)}")
    rng = np.random.default_rng(seed)
    return [
        write_clip(out / task / f"clip-{i + 1:02d}.mp4", task, rng)
        for task in list(PALETTES)[:tasks]
        for i in range(clips)
    ]
