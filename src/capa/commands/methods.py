"""Options shared by every command that runs a detector (`detect`, `kb calibrate`)."""

from __future__ import annotations

from typing import Annotated

import typer

from capa.commands.common import finite
from capa.novelty import DEFAULT_METHOD, METHOD_NAMES

_PANEL = "Detector"

MethodOpt = Annotated[
    str,
    typer.Option(
        "--method",
        help=f"Detector: {', '.join(METHOD_NAMES)}. `paper` is seed Eq. 1-6 exactly; `evidence` "
        "smooths and credits known words, and wins benchmarks/accuracy.py.",
        rich_help_panel=_PANEL,
    ),
]
AlphaOpt = Annotated[
    float | None,
    typer.Option(parser=finite(0, 1e6), help="paper: Eq. 4 additive smoothing (the seed uses 0).", rich_help_panel=_PANEL),
]
JaccardOpt = Annotated[
    str | None,
    typer.Option(
        help="paper: Eq. 3 as |W∩V_i|/|W| (observation, default) or |W∩V_i|/|W∪V_i| (classic).",
        rich_help_panel=_PANEL,
    ),
]
BetaOpt = Annotated[
    float | None,
    typer.Option(parser=finite(0, 1), help="evidence: credit for a keyword known from another task (0-1, default 0.7).",
                 rich_help_panel=_PANEL),
]
MuShareOpt = Annotated[
    float | None,
    typer.Option(parser=finite(0, 1e6, above=True), help="evidence: Dirichlet prior strength as a share of the mean task size (0.05).",
                 rich_help_panel=_PANEL),
]
DEFAULT = DEFAULT_METHOD
