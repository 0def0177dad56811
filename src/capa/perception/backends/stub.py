"""The offline, deterministic backends: for CI and for a first run without a model server.

Vision: a sentence of what can be computed from the pixels - brightness, the dominant colour
names, motion (for video keyframes), faces found by OpenCV's bundled Haar cascade, clutter.
A sidecar file overrides it: `clip.mp4.keywords.json` (a JSON list of keywords, or
{"keywords": [...]}) or `frame.jpg.txt` (a description). Text: the description's content words.
Bump a model's version when its output changes: stored observations are keyed by it.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from capa.kb.normalize import normalize_phrase
from capa.perception.backends.base import BackendError
from capa.perception.frames import Keyframe

# Hue bins on OpenCV's 0-179 scale, upper bounds.
_HUES = (
    (10, "red"),
    (22, "orange"),
    (35, "yellow"),
    (85, "green"),
    (100, "cyan"),
    (130, "blue"),
    (150, "purple"),
    (170, "pink"),
    (180, "red"),
)
_GENERIC = frozenset({"keyword", "colour", "color", "frame", "motion", "face", "plain", "scene"})


@lru_cache(maxsize=1)
def _face_cascade() -> cv2.CascadeClassifier | None:
    path = Path(cv2.data.haarcascades) / "haarcascade_frontalface_default.xml"  # type: ignore[attr-defined]
    cascade = cv2.CascadeClassifier(str(path))
    return None if cascade.empty() else cascade


def _sidecar(source: Path) -> str | None:
    keywords = source.with_name(source.name + ".keywords.json")
    if keywords.exists():
        try:
            data = json.loads(keywords.read_text("utf-8"))
        except (OSError, ValueError) as err:
            raise BackendError(f"{keywords}: not a JSON keyword list ({err})") from None
        if isinstance(data, dict):
            data = data.get("keywords")
        if not isinstance(data, list) or not all(isinstance(k, str) for k in data):
            raise BackendError(f"{keywords}: expected a JSON list of keyword strings")
        return "Keywords: " + ", ".join(data) + "."
    text = source.with_name(source.name + ".txt")
    if text.exists():
        return text.read_text("utf-8").strip()
    return None


def colour_names(hsv: np.ndarray, top: int = 2, share: float = 0.08) -> list[str]:
    h, s, v = hsv[..., 0].ravel(), hsv[..., 1].ravel(), hsv[..., 2].ravel()
    names = np.empty(h.shape, dtype=object)
    chroma = (s >= 60) & (v >= 50)
    bounds = np.array([b for b, _ in _HUES])
    labels = np.array([n for _, n in _HUES], dtype=object)
    names[chroma] = labels[np.searchsorted(bounds, h[chroma], side="right").clip(max=len(labels) - 1)]
    names[~chroma & (v < 50)] = "black"
    names[~chroma & (v >= 50) & (v < 190)] = "gray"
    names[~chroma & (v >= 190)] = "white"
    values, counts = np.unique(names.astype(str), return_counts=True)
    order = np.argsort(-counts, kind="stable")
    return [str(values[i]) for i in order[:top] if counts[i] / names.size >= share]


def describe_pixels(frame: Keyframe) -> str:
    image = cv2.imdecode(np.frombuffer(frame.jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise BackendError(f"{frame.source}: the keyframe could not be decoded")
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    value = float(hsv[..., 2].mean())
    light = "dark" if value < 60 else "dim" if value < 120 else "bright"
    edges = float((cv2.Canny(gray, 100, 200) > 0).mean())
    texture = "cluttered" if edges > 0.08 else "plain" if edges < 0.02 else "textured"
    colours = " and ".join(colour_names(hsv)) or "mixed colours"
    parts = [f"A {light}, {texture} scene: {colours}"]
    if frame.motion is not None:
        parts.append("still" if frame.motion < 0.003 else "moving" if frame.motion < 0.018 else "fast motion")
    cascade = _face_cascade()
    if cascade is not None:
        faces = cascade.detectMultiScale(gray, scaleFactor=1.1, minNeighbors=5, minSize=(24, 24))
        if len(faces):
            parts.append("one face, a person" if len(faces) == 1 else f"{len(faces)} faces, people")
    return "; ".join(parts) + "."


class StubVision:
    name = "stub"
    model = "stub-vision-1"
    slots: int | None = None

    async def describe(self, frame: Keyframe, prompt: str) -> str:
        return _sidecar(frame.source) or describe_pixels(frame)

    async def check(self, need_vision: bool = False) -> None:
        return None

    async def aclose(self) -> None:
        return None


class StubText:
    name = "stub"
    model = "stub-text-1"
    slots: int | None = None

    async def keywords(self, description: str, prompt: str, attempt: int = 0) -> str:
        words = [w for w in normalize_phrase(description) if w not in _GENERIC]
        return json.dumps({"keywords": list(dict.fromkeys(words))})

    async def check(self, need_vision: bool = False) -> None:
        return None

    async def aclose(self) -> None:
        return None
