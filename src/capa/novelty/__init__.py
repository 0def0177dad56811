"""Novelty detection over a knowledge-base snapshot: pure numpy functions, no database.

The method names live here, apart from the methods, so that the command line can list them
without loading numpy (`capa.novelty.methods` checks that the two agree).
"""

METHOD_NAMES = ("paper", "evidence", "hypotheses")
DEFAULT_METHOD = "hypotheses"  # wins benchmarks/accuracy.py; `paper` stays exactly as the seed
# `hypotheses`' thresholds, fitted once on held-out activity worlds 100-109 pooled
# (benchmarks/fit_hypotheses.py; the per-world spread is in docs/novelty.md). Here, not in the
# method's module, so that --help can say them without loading numpy.
HYPOTHESES_THRESHOLDS = (0.79, 0.34)
