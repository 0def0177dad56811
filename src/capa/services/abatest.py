"""`capa abatest`: run the ABA experiment for learners and store each run in the database."""

from __future__ import annotations

import platform
from collections.abc import Callable
from dataclasses import asdict

from capa import __version__
from capa.kb.aba_store import load_run, save_run
from capa.kb.base import KnowledgeBase
from capa.rl import aba
from capa.rl.learners import canonical, make_config


def versions() -> dict:
    import gymnasium
    import numpy
    import torch

    return {"capa": __version__, "python": platform.python_version(), "numpy": numpy.__version__,
            "torch": torch.__version__, "gymnasium": gymnasium.__version__}


def run_and_store(kb: KnowledgeBase, learner: str, config: aba.ABAConfig, overrides: dict[str, str],
                  progress: Callable[[int, int], None] = lambda done, total: None) -> dict:
    name = canonical(learner)
    result = aba.run(name, make_config(name, overrides), config, progress)
    return store(kb, result)


def _run_one(name: str, config: aba.ABAConfig, overrides: dict[str, str]) -> aba.ABAResult:
    import torch

    # One intra-op thread per worker: torch's spinning OpenMP threads on an oversubscribed
    # machine slow a run down by an order of magnitude (seen with DDQN beside ONA's processes).
    torch.set_num_threads(1)
    return aba.run(name, make_config(name, overrides), config)


def run_parallel(kb: KnowledgeBase, jobs: list[tuple[str, dict[str, str], aba.ABAConfig]], workers: int,
                 finished: Callable[[dict], None] = lambda run: None) -> list[dict]:
    """Each (learner, overrides, config) in its own process, `workers` at a time; each run is
    stored as it ends, so a long batch keeps what finished if it is stopped."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    runs = []
    # spawn, not fork: torch and numba threads do not survive a fork.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_run_one, canonical(name), config, overrides) for name, overrides, config in jobs]
        for future in as_completed(futures):
            run = store(kb, future.result())
            runs.append(run)
            finished(run)
    return sorted(runs, key=lambda r: r["id"])


def store(kb: KnowledgeBase, result: aba.ABAResult) -> dict:
    config, name = result.config, result.learner
    learner_config = result.learner_config
    with kb.begin() as conn:
        run_id = save_run(conn, learner=name, condition=config.condition, trials=config.trials, seed=config.seed,
                          config=asdict(config), learner_config=learner_config, versions=versions(),
                          seconds=result.seconds, steps=result.steps,
                          logs=[asdict(t) for t in result.trials], reports_events=result.reports_events)
        return load_run(conn, run_id)
