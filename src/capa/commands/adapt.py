"""`capa adapt`: deployment over a stream - detect, act / transfer / explore, learn from feedback."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capa.commands.common import JsonFlag, err, fmt, out, print_json, progress, state, table, wants_json
from capa.errors import InputError

def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _show(report: dict, plot: str | None) -> None:
    rows = [
        ["observations (labelled)", f"{report['observations']} ({report['labelled']})"],
        ["novelty-detection accuracy (seed 000: 89 %)", _pct(report["novelty_detection_accuracy"])],
        ["  against the AKB as it has grown", _pct(report["novelty_detection_accuracy_growing_akb"])],
        ["adaptation accuracy (seed 000: 80 %)", _pct(report["adaptation_accuracy"])],
        *[[f"  when the truth was {k}", _pct(v)] for k, v in report["adaptation_by_truth"].items()],
        ["decisions known / similar / unfamiliar",
         " / ".join(str(report["decisions"].get(k, 0)) for k in ("known", "similar", "unfamiliar"))],
        ["tasks made (transfer or explore)", len(report["tasks_learned"])],
    ]
    out.print(table(f"adapt run {report['run']} ({report['status']}): {report['source']}", ["", "value"], rows,
                    justify_right={"value"}))
    worst = sorted(report["confusion"].items(), key=lambda kv: -sum(kv[1].values()))[:15]
    out.print(table("per task: the sets chosen (most frequent first)", ["truth label", "chosen sets"],
                    [[label, ", ".join(f"{k} x{n}" for k, n in list(c.items())[:4])] for label, c in worst]))
    if plot:
        err.print(f"wrote {plot}")


def _report(kb, run_id: int, out_dir: Path | None) -> tuple[dict, str | None]:
    from capa.kb import adapt_store
    from capa.services import adapt_report

    with kb.begin() as conn:
        run = adapt_store.get_run(conn, run_id)
        if run is None:
            raise InputError(f"no adapt run {run_id}; `capa adapt list` shows them")
        steps = adapt_store.steps(conn, run_id)
    report = adapt_report.evaluate(run, steps)
    plot = str(adapt_report.plot(run, steps, out_dir / f"adapt{run_id}-curve.png")) if out_dir else None
    return report, plot


def adapt(
    ctx: typer.Context,
    source: Annotated[Path | None, typer.Argument(help="Keyword JSONL: one observation a line, in stream order; "
                                                      "\"task\" (and \"kind\", \"similar_to\") are feedback.")] = None,
    restart: Annotated[bool, typer.Option("--restart", help="Start over instead of resuming an unfinished run.")] = False,
    group_jaccard: Annotated[float, typer.Option(help="Unfamiliar observations at least this alike (keyword Jaccard) belong together.")] = 0.25,
    group_size: Annotated[int, typer.Option(help="... and this many of them become a new task.")] = 3,
    seed: Annotated[int, typer.Option(help="Which sentence of a set the robot says; same seed, same words.")] = 0,
    report_run: Annotated[int | None, typer.Option("--report", help="Show stored run N instead of running.")] = None,
    list_runs: Annotated[bool, typer.Option("--list", help="List the stored runs instead of running.")] = False,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Write the learning curve (PNG) here.")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Deploy the agent over a stream (seed 000, Sec. IV-V): each observation is detected
    against the AKB as it is now; a known one gets the policy's response set, a similar one
    becomes a new task transferred from the most similar (its set and action copied), an
    unfamiliar one is answered from the explore set and kept until enough like it make a
    task. Labels are the environment's feedback: a wrong set costs -1, updates the policy and
    moves the keywords where they belong. Each observation commits on its own; run it again
    after a kill and it resumes. Prints the seed's two accuracies.

    Example: capa kb synth --split stream --out stream.jsonl && capa adapt stream.jsonl --out plots/
    """
    kb = state(ctx).kb()
    if list_runs:
        _list(kb, wants_json(ctx, as_json))
        return
    if report_run is None:
        if source is None:
            raise InputError("give a JSONL stream to adapt over (capa adapt stream.jsonl), or --list / --report N")
        from capa.services import adapt as adapt_service

        config = adapt_service.AdaptConfig(seed=seed, group_jaccard=group_jaccard, group_size=group_size)
        with progress() as bar:
            job = bar.add_task("adapting", total=None)
            report_run = adapt_service.run(kb, source, config, restart=restart,
                                           progress=lambda done, total: bar.update(job, completed=done, total=total))
    report, plot = _report(kb, report_run, out_dir)
    if wants_json(ctx, as_json):
        print_json({**report, "plot": plot})
        return
    _show(report, plot)


def _list(kb, as_json: bool) -> None:
    from sqlalchemy import select

    from capa.kb.models import AdaptRun

    with kb.begin() as conn:
        runs = [dict(r) for r in conn.execute(select(AdaptRun.id, AdaptRun.source, AdaptRun.status, AdaptRun.position,
                                                     AdaptRun.total).order_by(AdaptRun.id)).mappings()]
    if as_json:
        print_json(runs)
        return
    out.print(table(f"{len(runs)} adapt runs", ["run", "source", "status", "done"],
                    [[r["id"], r["source"], r["status"], f"{r['position']}/{r['total']}"] for r in runs]))
