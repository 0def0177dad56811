"""Adaptation: the adapter over a stream, its steps, the AKB it grows, live input and reports."""
