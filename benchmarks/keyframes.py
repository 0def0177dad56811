"""Keyframe extraction against decoding the same video alone.

Writes a seeded synthetic video (default 60 s, 640 x 480, 25 fps, a cut every 1-2 s), then
times (a) a plain OpenCV read loop over every frame, (b) `capa.perception.frames.keyframes`
(PySceneDetect's AdaptiveDetector pass, then a seek to each scene's middle frame, resize and
JPEG). Prints both and the ratio decode-time / keyframe-time. Goal: >= 0.8x decode speed.

    python benchmarks/keyframes.py [--seconds 60] [--repeat 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from capa.perception.frames import KeyframeOptions, keyframes
from capa.synth.video import write_clip


def decode_only(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    n = 0
    while True:
        ok, _ = capture.read()
        if not ok:
            break
        n += 1
    capture.release()
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--max-frames", type=int, default=64)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for label, texture in (("textured (camera-like)", 40), ("flat colour", 0)):
            path = Path(tmp) / f"long-{texture}.mp4"
            clip = write_clip(
                path,
                "walking",
                np.random.default_rng(0),
                size=(640, 480),
                scenes=args.seconds * 2 // 3,
                texture=texture,
            )
            decode, extract = [], []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                frames = decode_only(path)
                decode.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                found = keyframes(path, KeyframeOptions(max_frames=args.max_frames))
                extract.append(time.perf_counter() - t0)
            d, e = min(decode), min(extract)
            print(
                f"{label}: {frames} frames ({frames / 25:.0f} s, 640x480 mp4v), {len(clip.cuts) + 1} scenes,"
                f" {len(found)} keyframes"
            )
            print(f"  decode only:          {d:6.2f} s  {frames / d:7.0f} frames/s")
            print(f"  keyframes (capa):     {e:6.2f} s  {frames / e:7.0f} frames/s")
            print(f"  speed vs decode-only: {d / e:.2f}x   goal >= 0.8x: {'met' if d / e >= 0.8 else 'MISSED'}")


if __name__ == "__main__":
    main()
