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
    learner_config = make_config(name, overrides)
    result = aba.run(name, learner_config, config, progress)
    with kb.begin() as conn:
        run_id = save_run(conn, learner=name, condition=config.condition, trials=config.trials, seed=config.seed,
                          config=asdict(config), learner_config=asdict(learner_config), versions=versions(),
                          seconds=result.seconds, steps=result.steps,
                          logs=[asdict(t) for t in result.trials])
        return load_run(conn, run_id)
