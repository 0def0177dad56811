"""Perception: keyframes from video and images, described by a vision model, distilled into
keywords by a text model (seed 000, section III-B.1)."""

import os

# An image whose header claims more pixels than this is refused before it is decoded: OpenCV
# would otherwise allocate what a tiny file claims (65 535 x 65 535 pixels: 12 GiB). Every camera
# and phone frame is far below it. Set before OpenCV first reads an image, which is when it looks;
# a value the user set is kept.
MAX_IMAGE_PIXELS = 1 << 27
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_IMAGE_PIXELS))
