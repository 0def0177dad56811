"""`capa tune`: Optuna searches a learner's settings on A1; studies live in the KB's database.

The seed's learners were "tuned such that the task could be reliably performed": the objective
is exactly that - trials meeting the success rule in A1 first, fewer epochs to it second
(`capa.rl.aba.parts.A1Outcome.value`). Every `every` epochs each setting reports the mean of its
trials' rolling means, and Optuna's median pruner stops a setting that is behind the median of
the others at the same epoch. Studies are stored through Optuna's RDB storage in the same
database URL as everything else (its tables beside capa's; `capa.kb.migrate`), and the best
setting so far is saved as a preset named after the study (`abatest --preset STUDY`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

from capa import __version__
from capa.core.errors import CapaError, InputError
from capa.kb.base import KnowledgeBase
from capa.rl import named_presets as presets
from capa.rl import spaces
from capa.rl.aba import experiment as aba
from capa.rl.aba.executors import Executor
from capa.rl.learners import canonical, make_config

if TYPE_CHECKING:
    from typing import Any

    from optuna.trial import Trial

log = logging.getLogger(__name__)

STORAGE_ATTEMPTS = 5
STARTUP_TRIALS = 5  # settings tried in full before the pruner judges any
WARMUP_REPORTS = 4  # a setting may be pruned from its 4th report on (Optuna: step >= n_warmup_steps)


@dataclass(frozen=True)
class TuneSpec:
    learner: str
    study: str
    settings: int = 20  # how many settings to try (Optuna trials) in this call
    trials: int = 10  # ABA trials per setting
    seed: int = 0
    max_epochs: int = 500  # A1's cap per trial
    success_window: int = 100
    every: int = 25  # epochs between reports to the pruner
    table1: bool = False  # search Table 1's settings too
    ranges: dict[str, str] = field(default_factory=dict)
    fixed: dict[str, str] = field(default_factory=dict)  # --set: the same for every setting

    def config(self) -> aba.ABAConfig:
        return aba.ABAConfig(
            condition="simple",
            trials=self.trials,
            seed=self.seed,
            max_epochs=self.max_epochs,
            success_window=self.success_window,
        )

    def identity(self, params: tuple[spaces.Param, ...]) -> dict:
        """What a study is fixed to: resuming it with anything else would mix two searches."""
        return {
            "learner": self.learner,
            "trials": self.trials,
            "seed": self.seed,
            "max_epochs": self.max_epochs,
            "success_window": self.success_window,
            "every": self.every,
            "fixed": self.fixed,
            "space": {p.name: p.describe() for p in params},
        }


def optuna_module() -> Any:
    try:
        import optuna
    except ImportError:
        raise CapaError("capa tune needs Optuna: pip install 'capa[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def heartbeat_seconds() -> int:
    """How often a setting being tried says it is alive (`CAPA_TUNE_HEARTBEAT`, default 60)."""
    import os

    raw = os.environ.get("CAPA_TUNE_HEARTBEAT", "60")
    if not raw.isdigit() or int(raw) < 1:
        raise InputError(f"CAPA_TUNE_HEARTBEAT={raw!r}: whole seconds, at least 1")
    return int(raw)


def storage(kb: KnowledgeBase, heartbeat: bool = False) -> Any:
    """Optuna's RDB storage on the KB's URL. With `heartbeat`, each setting being tried records
    a heartbeat, and a setting whose process was killed (no heartbeat for 3 intervals) is marked
    failed when the study is next optimised, instead of staying `running` for ever."""
    optuna = optuna_module()
    if kb.url in ("sqlite://", "sqlite:///:memory:"):
        raise InputError("capa tune needs a database file or server: the study is stored there")
    import warnings

    from sqlalchemy import exc

    sqlite = kb.url.startswith("sqlite")
    kwargs = {"connect_args": {"timeout": 60}} if sqlite else {"pool_pre_ping": True}
    beat: dict[str, int] = {}
    if heartbeat:
        interval = heartbeat_seconds()
        beat = {"heartbeat_interval": interval, "grace_period": 3 * interval}
    for attempt in range(STORAGE_ATTEMPTS):
        try:
            with warnings.catch_warnings():
                # Optuna calls heartbeats experimental (since 2.9): its warning would open every tune
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                return optuna.storages.RDBStorage(kb.url, engine_kwargs=kwargs, **beat)
        except exc.DBAPIError as err:
            # Optuna creates its tables without a lock: two processes tuning a new database at
            # once race, and the loser finds the winner's tables ("already exists"). Again,
            # it finds them made.
            if attempt + 1 == STORAGE_ATTEMPTS:
                raise CapaError(f"cannot open the study storage: {str(err.orig).splitlines()[0]}") from None
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def tune(
    kb: KnowledgeBase,
    spec: TuneSpec,
    executor: Executor,
    progress: Callable[[int, int], None] = lambda done, total: None,
) -> dict:
    """Try `spec.settings` more settings in study `spec.study`; the study's summary."""
    optuna = optuna_module()
    learner = canonical(spec.learner)
    spec = TuneSpec(**{**asdict(spec), "learner": learner})
    presets.check_name(spec.study)
    params = spaces.space(learner, spec.table1, spec.ranges)
    both = sorted(set(spec.fixed) & {p.name for p in params})
    if both:
        raise InputError(f"--set {', '.join(both)}: searched in this study; narrow it with --range instead")
    make_config(learner, spec.fixed)  # a bad --set fails before any study is made
    config = spec.config()
    study = open_study(kb, spec.study, spec.seed, spec.every, spec.identity(params))

    def objective(trial: Trial) -> float:
        settings = {**spec.fixed, **spaces.suggest_all(params, trial)}

        def report(epochs: int, cap: int, value: float | None) -> bool:
            if value is None:
                return False
            trial.report(value, epochs)
            return trial.should_prune()

        outcome = executor.evaluate(learner, settings, config, spec.every, report)
        trial.set_user_attr("seconds", round(outcome.seconds, 2))
        if outcome.stopped:
            raise optuna.TrialPruned()
        trial.set_user_attr("reached", outcome.reached)
        trial.set_user_attr("median_epochs", outcome.median_epochs)
        return outcome.value

    n_jobs = max(1, executor.workers) if executor.name == "ray" else 1
    study.optimize(
        objective,
        n_trials=spec.settings,
        n_jobs=n_jobs,
        callbacks=[counter(progress, spec.settings)],
        catch=(InputError,),
    )
    summary = show(kb, spec.study)
    best = summary["best"]
    if best is not None:
        presets.save(
            kb,
            spec.study,
            learner,
            {**spec.fixed, **best["params"]},
            f"capa tune study {spec.study}, setting {best['number']}: {best['reached']}/{spec.trials} "
            f"trials met the rule in A1, median epochs {median_text(best['median_epochs'], spec.max_epochs)}",
        )
        summary["preset"] = spec.study
    return summary


def median_text(median: float, cap: int) -> str:
    """A setting's median epochs to the rule, as `tune show` and a preset's note both say it:
    ">cap" where more than half its trials never met the rule (each counted as cap + 1)."""
    return f">{cap}" if median > cap else f"{median:g}"


def open_study(kb: KnowledgeBase, name: str, seed: int, every: int, identity: dict, **extra_attrs: object) -> Any:
    """Study `name` (made if new, maximised, TPE seeded, median pruner after `every`-epoch
    reports); one already made with another `identity` is refused."""
    optuna = optuna_module()
    study = optuna.create_study(
        study_name=name,
        storage=storage(kb, heartbeat=True),
        direction="maximize",
        load_if_exists=True,
        sampler=optuna.samplers.TPESampler(seed=seed),
        pruner=optuna.pruners.MedianPruner(n_startup_trials=STARTUP_TRIALS, n_warmup_steps=WARMUP_REPORTS * every),
    )
    if study.user_attrs:
        differ = [k for k, v in identity.items() if study.user_attrs.get(k) != _jsonable(v)]
        if differ:
            raise InputError(
                f"study {name!r} was made with other {', '.join(differ)}; "
                "give another --study (`capa tune show STUDY` shows its settings)"
            )
    else:
        for key, value in {**identity, "capa": __version__, **extra_attrs}.items():
            study.set_user_attr(key, value)
    return study


def counter(progress: Callable[[int, int], None], total: int) -> Callable[[Any, Any], None]:
    """An Optuna callback: `progress(settings finished, total)`."""
    done = 0

    def counted(study: Any, trial: Any) -> None:
        nonlocal done
        done += 1
        progress(done, total)

    return counted


def _jsonable(value: object) -> Any:
    import json

    return json.loads(json.dumps(value))


def list_studies(kb: KnowledgeBase) -> list[dict]:
    optuna = optuna_module()
    rows = []
    for s in optuna.get_all_study_summaries(storage(kb), include_best_trial=True):
        best = s.best_trial
        rows.append(
            {
                "study": s.study_name,
                "learner": s.user_attrs.get("learner"),
                "settings_tried": s.n_trials,
                "best_value": best.value if best else None,
                "best_reached": best.user_attrs.get("reached") if best else None,
                "trials": s.user_attrs.get("trials"),
                "started": s.datetime_start,
            }
        )
    return rows


def show(kb: KnowledgeBase, name: str) -> dict:
    optuna = optuna_module()
    try:
        study = optuna.load_study(study_name=name, storage=storage(kb))
    except KeyError:
        raise InputError(f"no study {name!r}; `capa tune list` shows them") from None
    tried = []
    for t in study.trials:
        tried.append(
            {
                "number": t.number,
                "state": t.state.name.lower(),
                "value": t.value,
                "params": dict(t.params),
                "reached": t.user_attrs.get("reached"),
                "median_epochs": t.user_attrs.get("median_epochs"),
                "seconds": t.user_attrs.get("seconds"),
                "last_report": (max(t.intermediate_values), t.intermediate_values[max(t.intermediate_values)])
                if t.intermediate_values
                else None,
            }
        )
    complete = [t for t in tried if t["state"] == "complete"]
    best = max(complete, key=lambda t: t["value"]) if complete else None
    if best is not None:
        best = {**best, "params": {k: str(v) for k, v in best["params"].items()}}
    return {"study": name, "attrs": dict(study.user_attrs), "settings_tried": tried, "best": best}
