"""Shared ground: errors, settings, limits, files, signals."""
