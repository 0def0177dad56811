"""Novelty detection over a knowledge-base snapshot: pure numpy functions, no database."""
