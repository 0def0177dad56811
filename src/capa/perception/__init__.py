"""Perception: keyframes from video and images, described by a vision model, distilled into
keywords by a text model (seed 000, section III-B.1)."""
