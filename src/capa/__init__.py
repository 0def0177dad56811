"""capa: notice when the world has changed, and adapt without retraining from scratch."""

__version__ = "0.1.0"
