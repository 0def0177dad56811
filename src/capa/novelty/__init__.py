"""Novelty detection over a knowledge-base snapshot: pure numpy functions, no database.

The method names live here, apart from the methods, so that the command line can list them
without loading numpy (`capa.novelty.methods` checks that the two agree).
"""

METHOD_NAMES = ("paper", "evidence", "hypotheses")
DEFAULT_METHOD = "hypotheses"  # wins benchmarks/accuracy.py; `paper` stays exactly as the seed
