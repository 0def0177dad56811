"""`capa kb calibrate`: fit the known / similar thresholds on labelled held-out data, and list
the fitted ones."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape

from capa.commands.common import JsonFlag, err, fmt, out, print_json, state, table, wants_json
from capa.commands.methods import (
    DEFAULT,
    AlphaOpt,
    BetaOpt,
    JaccardOpt,
    MethodOpt,
    MuShareOpt,
    ParamOpt,
    method_from_options,
)
from capa.core.errors import InputError

if TYPE_CHECKING:
    from capa.kb.base import KnowledgeBase


def calibrate(
    ctx: typer.Context,
    stream: Annotated[
        Path | None, typer.Argument(dir_okay=False, help="Labelled held-out JSONL (kind/similar_to, or known tasks).")
    ] = None,
    listing: Annotated[
        bool,
        typer.Option(
            "--list",
            help="List the stored calibrations instead, and which one "
            "`capa detect` uses for each method and parameters.",
        ),
    ] = False,
    self_fit: Annotated[
        bool,
        typer.Option(
            "--self",
            help="Fit `hypotheses` on the KB's own observations, no labels "
            "needed (what `kb build` does after each build).",
        ),
    ] = False,
    method_name: MethodOpt = DEFAULT,
    alpha: AlphaOpt = None,
    jaccard: JaccardOpt = None,
    beta: BetaOpt = None,
    mu_share: MuShareOpt = None,
    params: ParamOpt = None,
    as_json: JsonFlag = False,
) -> None:
    """Fit the known / similar thresholds on labelled held-out data and store them.

    Grid search (step 0.01) for the pair that maximises decision accuracy. `capa detect`
    then uses the latest calibration of its method unless thresholds are given. Calibrate on
    data that is neither the training set nor the data you report results on.

    A calibration belongs to its method and parameters: `detect --method paper --alpha 1`
    reads only one fitted with alpha 1.

    Example: capa kb synth --split stream --sample-seed 1 --out cal.jsonl && capa kb calibrate cal.jsonl

    `--self` needs no labels: the KB holds its tasks out in turn (their frames then play new
    tasks), makes derived tasks by mixing a task's frames with a held-out one's, and fits the
    detector's shares, its parent-share prior and the thresholds on those frames. A labelled
    calibration, when present, wins over it for the thresholds.

    Example: capa kb calibrate --list

    Example: capa kb calibrate --self
    """
    if sum([listing, self_fit, stream is not None]) > 1:
        raise InputError("give one of: a STREAM to fit on, --self, --list")
    if listing:
        _list_calibrations(ctx, as_json)
        return
    if self_fit:
        _self_calibrate(ctx, as_json)
        return
    if stream is None:
        raise InputError("give a labelled STREAM to fit thresholds on (or --list to see the stored ones)")
    from capa.kb.queries import task_names
    from capa.novelty.evaluate import truth_of
    from capa.services import detection
    from capa.services.jsonl import check_paths, read_lines

    method = method_from_options(method_name, params, alpha=alpha, jaccard=jaccard, beta=beta, mu_share=mu_share)
    kb = state(ctx).kb()
    check_paths([stream])
    with kb.begin() as conn:
        known = set(task_names(conn))
    words, truths = [], []
    for line in read_lines(
        [stream],
        need_task=False,
        strict=False,
        on_bad=lambda m: err.print(f"[yellow]warning:[/] skipped {escape(m)}", markup=True),
    ):
        truth = truth_of(line.raw, known)
        if truth is not None:
            words.append(list(line.record.keywords))
            truths.append(truth)
    if not truths:
        raise InputError(f"{stream} has no labelled lines to calibrate on (need kind, or a known task)")
    result = detection.fit_thresholds(kb, method, words, truths)
    if wants_json(ctx, as_json):
        print_json(result)
        return
    before, after = result["before"], result["after"]
    out.print(
        table(
            f"calibration #{result['calibration']} for method {method.name} on {len(truths)} observations",
            ["", "known >=", "similar >=", "decision accuracy", "task accuracy"],
            [
                [
                    f"method defaults ({result['defaults_from']})",
                    result["default_known"],
                    result["default_similar"],
                    fmt(before["decision_accuracy"], 3),
                    fmt(before["task_accuracy"], 3),
                ],
                [
                    "fitted",
                    result["known"],
                    result["similar"],
                    fmt(after["decision_accuracy"], 3),
                    fmt(after["task_accuracy"], 3),
                ],
            ],
        )
    )


def self_calibration(kb: KnowledgeBase) -> dict | None:
    """Fit the detector on the KB itself; a KB too small to fit keeps the packaged settings,
    with one warning line."""
    from capa.novelty.selfcal import CannotFit
    from capa.services.detection import self_calibrate

    try:
        fitted = self_calibrate(kb)
    except CannotFit as why:
        err.print(f"[yellow]warning:[/] {escape(str(why))}; detect keeps the packaged thresholds", markup=True)
        return None
    if not fitted["unchanged"]:
        err.print(
            f"self-calibration #{fitted['calibration']}: known >= {fitted['known']:.2f}, similar >= "
            f"{fitted['similar']:.2f} (simulated accuracy {fitted['accuracy']:.3f}); `capa detect` uses it",
            highlight=False,
        )
        warn_if_inseparable(fitted)
    return fitted


# Below this the KB's own simulation is mostly wrong: on 41 family worlds the two under it
# (0.43, 0.59) are the ones whose tasks draw on one small vocabulary, and their streams were
# decided 0.49 right; every other world simulated 0.87 or more.
INSEPARABLE_BELOW = 0.75


def warn_if_inseparable(fitted: dict) -> None:
    """One warning line where the KB's tasks share so much that its own simulation fails."""
    if fitted["accuracy"] >= INSEPARABLE_BELOW:
        return
    recall = ", ".join(f"{c} {v:.2f}" for c, v in fitted["recall"].items())
    err.print(
        f"[yellow]warning:[/] on frames simulated from its own observations this KB decides only "
        f"{fitted['accuracy']:.0%} right (recall {recall}): its tasks share most of their words, so "
        "detect's verdicts will often be wrong; observations with words that tell the tasks apart help",
        markup=True,
        highlight=False,
    )


def _self_calibrate(ctx: typer.Context, as_json: bool) -> None:
    from capa.services.detection import self_calibrate

    result = self_calibrate(state(ctx).kb())  # CannotFit is a CapaError: one error line
    warn_if_inseparable(result)
    if wants_json(ctx, as_json):
        print_json(result)
        return
    frames = result["provenance"]["frames"]
    rows = [
        ["known >=", fmt(result["known"], 2)],
        ["similar >=", fmt(result["similar"], 2)],
        *[[name, fmt(value, 4)] for name, value in result["params"].items()],
        [
            "simulated frames (known / similar / unfamiliar)",
            f"{frames['known']} / {frames['similar']} / {frames['unfamiliar']}",
        ],
        ["tasks held out in turn", result["provenance"]["removed_tasks"]],
        # A fit stored before session 22 scored its frames one at a time.
        ["simulated frames scored", result["provenance"].get("scored", "one at a time")],
        ["simulated decision accuracy", fmt(result["accuracy"], 3)],
        *[[f"simulated {c} recall", fmt(v, 3)] for c, v in result["recall"].items()],
    ]
    note = " (the KB has not changed since)" if result["unchanged"] else ""
    out.print(
        table(
            f"self-calibration #{result['calibration']} at KB revision {result['kb_revision']}{note}",
            ["", "value"],
            rows,
            justify_right={"value"},
        )
    )


def _list_calibrations(ctx: typer.Context, as_json: bool) -> None:
    from capa.kb.queries import calibrations

    with state(ctx).kb().begin() as conn:
        rows = calibrations(conn)
    if wants_json(ctx, as_json):
        print_json(rows)
        return
    if not rows:
        out.print("no calibrations yet (capa kb calibrate STREAM fits one)")
        return
    from capa.novelty.methods import METHODS, make_method

    def changed(r: dict) -> str:  # only what differs from the method's defaults, to stay readable
        if r["method"] not in METHODS:
            return " ".join(f"{k}={v}" for k, v in r["params"].items())
        default = make_method(r["method"]).describe()
        diff = [f"{k}={v}" for k, v in r["params"].items() if default.get(k) != v]
        return " ".join(diff) or "defaults"

    out.print(
        table(
            "calibrations, newest first (in use: what detect reads for that method and parameters)",
            ["#", "method", "fitted on", "parameters", "known", "similar", "accuracy", "lines", "revision", "in use"],
            [
                [
                    r["id"],
                    r["method"],
                    "the KB itself" if r["kind"] == "self" else "labelled lines",
                    changed(r),
                    r["known"],
                    r["similar"],
                    fmt(r["accuracy"], 3),
                    r["observations"],
                    r["kb_revision"],
                    "yes" if r["in_use"] else "",
                ]
                for r in rows
            ],
            justify_right={"#", "known", "similar", "accuracy", "lines", "revision"},
        )
    )
