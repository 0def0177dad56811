"""The dashboard's experiment pages: `capa abatest` runs (status, heartbeat, each phase's median
and IQR, the seed's Fig. 2-style curves with the per-trial panel as a PNG, and for the capa
learner its detections and each decision with its explanation, also drawn on the curves) and
`capa tune` studies, read from the same database as the AKB."""

from __future__ import annotations

import tempfile
import threading
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import Response

from capa.kb.base import KnowledgeBase

_PLOTTING = threading.Lock()  # pyplot keeps global state: one figure at a time
MAX_DECISIONS = 1000  # a run page lists at most this many (a 30-trial capa run has ~200)


def add_routes(app: FastAPI, kb: KnowledgeBase, guard: list, answers: dict, missing: dict) -> None:
    from capa.kb.aba_store import list_runs, load_run
    from capa.rl.aba import report, sailon

    def found(run_id: int) -> dict:
        with kb.begin() as conn:
            run = load_run(conn, run_id)
        if run is None:
            raise HTTPException(404, f"no abatest run {run_id} in this database (GET /runs lists them)")
        return run

    def has_studies() -> bool:
        """Optuna's tables are there: asked first, since opening its storage would make them."""
        from sqlalchemy import inspect

        return inspect(kb.engine).has_table("studies")

    @app.get("/runs", dependencies=guard, responses=answers, summary="The abatest runs stored here")
    def runs() -> list[dict]:
        with kb.begin() as conn:
            return list_runs(conn)

    @app.get(
        "/runs/{run_id}",
        dependencies=guard,
        responses={**answers, **missing},
        summary="One abatest run: its settings, each phase's trials, median and IQR, and the capa "
        "learner's detections (SAIL-ON figures) and decisions with their explanations",
    )
    def run(run_id: Annotated[int, PathParam(ge=1, le=2**53)]) -> dict[str, Any]:
        found_run = found(run_id)
        keep = (
            "id",
            "learner",
            "condition",
            "trials",
            "seed",
            "seconds",
            "steps",
            "status",
            "created_at",
            "updated_at",
            "heartbeat_seconds",
            "config",
            "learner_config",
        )
        decided = report.decisions(found_run)
        return {
            **{k: found_run.get(k) for k in keep},
            "phases": report.summary(found_run),
            "novelty": sailon.detection(found_run),  # None: a learner that reports no events
            "decisions": decided[:MAX_DECISIONS],
            "decisions_total": len(decided),
        }

    @app.get(
        "/runs/{run_id}/plot.png",
        dependencies=guard,
        responses={**answers, **missing},
        response_class=Response,
        summary="The run's curves (median and IQR) and per-trial panel",
    )
    def plot(run_id: Annotated[int, PathParam(ge=1, le=2**53)]) -> Response:
        found_run = found(run_id)
        with _PLOTTING, tempfile.TemporaryDirectory(prefix="capa-plot-") as tmp:
            data = report.plot(found_run, Path(tmp) / "run.png").read_bytes()
        return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.get("/studies", dependencies=guard, responses=answers, summary="The capa tune studies stored here")
    def studies() -> list[dict]:
        from capa.core.errors import CapaError
        from capa.rl.aba.tune import list_studies

        if not has_studies():
            return []
        try:
            return list_studies(kb)
        except CapaError:  # Optuna is not installed here
            return []

    @app.get(
        "/studies/{name}",
        dependencies=guard,
        responses={**answers, **missing},
        summary="One tune study: every setting tried (complete or pruned), its value, and the best",
    )
    def study(name: Annotated[str, PathParam(max_length=200)]) -> dict[str, Any]:
        from capa.core.errors import CapaError
        from capa.rl.aba.tune import show

        if not has_studies():
            raise HTTPException(404, f"no study {name!r} in this database (GET /studies lists them)")
        try:
            return show(kb, name)
        except CapaError as err:  # no such study, or no Optuna here
            raise HTTPException(404, str(err)) from None
