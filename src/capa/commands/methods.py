"""Options shared by every command that runs a detector (`detect`, `kb calibrate`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

import typer

from capa.commands.common import finite
from capa.novelty import DEFAULT_METHOD, METHOD_NAMES

if TYPE_CHECKING:
    from capa.novelty.methods import Method

_PANEL = "Detector"

MethodOpt = Annotated[
    str,
    typer.Option(
        "--method",
        help=f"Detector: {', '.join(METHOD_NAMES)}. `hypotheses` (default) weighs known task / "
        "derived new task / unrelated new task by their posterior, and wins benchmarks/accuracy.py; "
        "`paper` is seed Eq. 1-6 exactly; `evidence` smooths and credits known words.",
        rich_help_panel=_PANEL,
    ),
]
ParamOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--param",
        "-p",
        metavar="NAME=VALUE",
        help="Any parameter of the method, repeatable, e.g. -p rho_u=0.4 -p eps=0.1 (the names and "
        "defaults are in docs/novelty.md and `capa kb calibrate --list`).",
        rich_help_panel=_PANEL,
    ),
]
AlphaOpt = Annotated[
    float | None,
    typer.Option(
        parser=finite(0, 1e6), help="paper: Eq. 4 additive smoothing (the seed uses 0).", rich_help_panel=_PANEL
    ),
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
    typer.Option(
        parser=finite(0, 1),
        help="evidence: credit for a keyword known from another task (0-1, default 0.7).",
        rich_help_panel=_PANEL,
    ),
]
MuShareOpt = Annotated[
    float | None,
    typer.Option(
        parser=finite(0, 1e6, above=True),
        help="evidence: Dirichlet prior strength as a share of the mean task size (0.05).",
        rich_help_panel=_PANEL,
    ),
]
DEFAULT = DEFAULT_METHOD


def parse_params(pairs: list[str] | None) -> dict[str, float | str]:
    """`-p name=value` pairs: numbers must be finite; a word (`jaccard=classic`) stays a word."""
    out: dict[str, float | str] = {}
    for pair in pairs or []:
        name, sep, value = pair.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise typer.BadParameter(f"{pair!r} is not NAME=VALUE", param_hint="--param")
        try:
            out[name] = finite()(value)
        except ValueError as err:
            if any(ch.isdigit() for ch in value) or value.strip().lower() in ("nan", "inf", "-inf", "infinity"):
                raise typer.BadParameter(f"{name}: {err}", param_hint="--param") from None
            out[name] = value.strip()
    return out


def method_from_options(name: str, params: list[str] | None, **flags: object) -> Method:
    """The detector `name` from `--param` pairs and the per-method flags (a flag given wins)."""
    from capa.novelty.methods import make_method  # numpy loads when a detector is made

    return make_method(name, **{**parse_params(params), **{k: v for k, v in flags.items() if v is not None}})
