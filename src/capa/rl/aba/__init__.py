"""Seed 001's ABA experiment: runs, parts, reports, SAIL-ON metrics, checkpoints, tuning."""
