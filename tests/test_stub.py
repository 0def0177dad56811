"""The offline stub backends: what they compute, sidecars, determinism."""

import asyncio
import json
from pathlib import Path

import cv2
import numpy as np

from capa.perception.backends.base import parse_keywords
from capa.perception.backends.stub import StubText, StubVision, colour_names
from capa.perception.frames import image_keyframe, keyframes
from capa.synth.video import COLOURS, write_clip


def describe(path: Path) -> str:
    return asyncio.run(StubVision().describe(image_keyframe(path), "prompt"))


def keywords(description: str) -> list[str]:
    return parse_keywords(asyncio.run(StubText().keywords(description, "prompt")))


def solid(path: Path, bgr, square=None) -> Path:
    image = np.empty((240, 320, 3), np.uint8)
    image[:] = bgr
    if square:
        cv2.rectangle(image, (100, 60), (200, 160), square, -1)
    cv2.imwrite(str(path), image)
    return path


def test_colours_and_brightness_are_named(tmp_path):
    text = describe(solid(tmp_path / "b.png", COLOURS["blue"], COLOURS["white"]))
    assert "blue and white" in text and "bright" in text
    assert "black" in describe(solid(tmp_path / "k.png", COLOURS["black"]))
    assert "dark" in describe(solid(tmp_path / "k.png", COLOURS["black"]))


def test_colour_names_by_share():
    hsv = cv2.cvtColor(np.full((10, 10, 3), COLOURS["green"], np.uint8), cv2.COLOR_BGR2HSV)
    assert colour_names(hsv) == ["green"]


def test_motion_words_come_from_the_video(tmp_path):
    fast = keyframes(write_clip(tmp_path / "f.mp4", "walking", np.random.default_rng(0), scenes=1).path)[0]
    still = keyframes(write_clip(tmp_path / "s.mp4", "sitting down", np.random.default_rng(0), scenes=1).path)[0]
    assert "fast motion" in asyncio.run(StubVision().describe(fast, ""))
    assert "still" in asyncio.run(StubVision().describe(still, ""))


def test_a_face_is_found_with_the_bundled_cascade(tmp_path):
    # A drawn face: the Haar cascade's eye-nose-mouth contrast pattern on a skin-tone oval.
    image = np.full((240, 320, 3), 230, np.uint8)
    cv2.ellipse(image, (160, 120), (60, 80), 0, 0, 360, (120, 160, 210), -1)
    for x in (135, 185):
        cv2.ellipse(image, (x, 100), (14, 7), 0, 0, 360, (30, 30, 30), -1)
    cv2.rectangle(image, (150, 110), (170, 140), (90, 120, 170), -1)
    cv2.ellipse(image, (160, 160), (25, 8), 0, 0, 360, (40, 40, 120), -1)
    path = tmp_path / "face.png"
    cv2.imwrite(str(path), image)
    text = describe(path)
    if "face" not in text:  # the cascade is a detector, not a promise: say what it saw
        raise AssertionError(f"no face found in a drawn face: {text}")
    assert "person" in keywords(text)


def test_sidecars_override_the_pixels(tmp_path):
    img = solid(tmp_path / "frame.jpg", COLOURS["red"])
    (tmp_path / "frame.jpg.txt").write_text("A woman drinks coffee from a cup.")
    assert describe(img) == "A woman drinks coffee from a cup."
    assert keywords(describe(img)) == ["woman", "drink", "coffee", "cup"]
    (tmp_path / "frame.jpg.keywords.json").write_text(json.dumps(["Cups", "kettle"]))
    assert keywords(describe(img)) == ["cup", "kettle"]


def test_the_stub_is_deterministic(tmp_path):
    img = solid(tmp_path / "d.png", COLOURS["purple"], COLOURS["yellow"])
    assert describe(img) == describe(img)
    assert keywords(describe(img)) == ["bright", "purple", "yellow"]
