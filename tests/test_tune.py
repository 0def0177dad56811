"""capa tune: the A1 objective by hand, search spaces, studies in the KB's database, presets."""

from __future__ import annotations

import json
import time
from dataclasses import asdict

import pytest

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.rl import spaces
from capa.rl.aba import experiment as aba
from capa.rl.aba import tune as tune_service
from capa.rl.aba.executors import LocalExecutor
from capa.rl.aba.parts import A1Outcome, evaluate_a1

optuna = pytest.importorskip("optuna")

SMALL = ["--trials", "2", "--max-epochs", "30", "--success-window", "5", "--every", "5"]


def outcome(reached: int, median: float, final: float, cap: int = 100) -> A1Outcome:
    return A1Outcome(
        trials=4, reached=reached, median_epochs=median, cap=cap, curve=[(25, final)], stopped=False, seconds=0.0
    )


def test_the_objective_counts_trials_meeting_the_rule_first_then_epochs_then_the_rolling_mean():
    # 3 of 4 met the rule, median 40 epochs, cap 100: 3 + (101 - 40 + 200/400) / 102
    assert outcome(3, 40, 200).value == pytest.approx(3 + 61.5 / 102)
    assert outcome(3, 99, 0).value > outcome(2, 1, 200).value  # one more trial beats any speed
    assert outcome(2, 30, 0).value > outcome(2, 31, 200).value  # then fewer epochs
    assert outcome(0, 101, 150).value > outcome(0, 101, 20).value  # none met it: the rolling mean
    assert outcome(0, 101, 200).value < 1


def test_a_range_narrows_the_space_and_never_leaves_it():
    lr = [p for p in spaces.space("ddqn", table1=True, ranges={"lr": "0.0005:0.002"}) if p.name == "lr"][0]
    assert (lr.low, lr.high, lr.log) == (0.0005, 0.002, True)
    loss = [p for p in spaces.space("ddqn", ranges={"loss": "mse"}) if p.name == "loss"][0]
    assert loss.choices == ("mse",)
    with pytest.raises(InputError, match="outside the search space"):
        spaces.space("ddqn", table1=True, ranges={"lr": "0.0001:0.5"})
    with pytest.raises(InputError, match="add --table1"):
        spaces.space("ddqn", ranges={"lr": "0.0005:0.002"})
    with pytest.raises(InputError, match="choose from"):
        spaces.space("ddqn", ranges={"loss": "l1"})
    assert [p.name for p in spaces.space("q")] == ["decay_every"]  # the seed gives Q everything else


@pytest.mark.parametrize(
    "args,message",
    [
        (["--learner", "q", "--range", "lr=0:5", "--table1"], "outside the search space"),
        (["--learner", "q", "--range", "nothing=1:2"], "not searched for q"),
        (["--learner", "ddqn", "--range", "buffer=nan:5"], "LOW <= HIGH"),
        (["--learner", "ddqn", "--set", "buffer=2000", "--range", "buffer=1000:3000"], "searched in this study"),
        (["--learner", "ddqn", "--study", "bad name!"], "letters, digits"),
        (["--learner", "ddqn", "--max-epochs", "3"], "below the 100-epoch success window"),
        (["--learner", "ddqn", "--executor", "spark"], "choose local or ray"),
    ],
)
def test_bad_tune_input_is_one_line_and_exit_2_with_nothing_stored(cli, db_url, args, message):
    result = cli("tune", *args)
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert json.loads(cli("tune", "list", "--json").stdout) == []


def test_tune_stores_the_study_beside_the_kb_and_its_best_becomes_a_preset(cli, db_url):
    result = cli("tune", "--learner", "pg", "--table1", "--settings", "3", *SMALL, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["preset"] == "pg-a1" and len(summary["settings_tried"]) == 3
    best = summary["best"]
    values = [t["value"] for t in summary["settings_tried"] if t["state"] == "complete"]
    assert best["value"] == max(values)
    # One database: Optuna's tables beside capa's, and capa still opens it.
    with KnowledgeBase(db_url) as kb, kb.engine.connect() as conn:
        tables = {r[0] for r in conn.exec_driver_sql("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"studies", "trials", "aba_runs", "presets", "capa_version"} <= tables
    listed = json.loads(cli("tune", "list", "--json").stdout)
    assert [(s["study"], s["learner"], s["settings_tried"]) for s in listed] == [("pg-a1", "pg", 3)]
    # The preset is the best setting; abatest runs with it.
    run = json.loads(
        cli(
            "abatest",
            "--learner",
            "pg",
            "--preset",
            "pg-a1",
            "--trials",
            "1",
            "--max-epochs",
            "10",
            "--success-window",
            "5",
            "--json",
        ).stdout
    )
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        from capa.kb.aba_store import load_run

        learner_config = load_run(conn, run["run"])["learner_config"]
    assert learner_config["lr"] == pytest.approx(float(best["params"]["lr"]))
    assert learner_config["gamma"] == pytest.approx(float(best["params"]["gamma"]))
    # The preset's note gives the median as `tune show` does: ">30" when most trials missed the cap.
    source = next(p["source"] for p in json.loads(cli("tune", "presets", "--json").stdout) if p["name"] == "pg-a1")
    median = best["median_epochs"]
    assert f"median epochs {'>30' if median > 30 else f'{median:g}'}" in source
    # Again: the study grows; a study made another way is refused.
    assert cli("tune", "--learner", "pg", "--table1", "--settings", "1", *SMALL).exit_code == 0
    assert len(json.loads(cli("tune", "show", "pg-a1", "--json").stdout)["settings_tried"]) == 4
    other = cli("tune", "--learner", "pg", "--settings", "1", *SMALL)
    assert other.exit_code == 2 and "was made with other space" in other.output


def test_same_seed_same_settings_tried(cli):
    for study in ("one", "two"):
        assert cli("tune", "--learner", "ddqn", "--study", study, "--settings", "2", *SMALL).exit_code == 0
    one, two = (json.loads(cli("tune", "show", s, "--json").stdout)["settings_tried"] for s in ("one", "two"))
    assert [(t["params"], t["value"]) for t in one] == [(t["params"], t["value"]) for t in two]


def test_unknown_study_and_preset_are_one_line_exit_2(cli):
    result = cli("tune", "show", "nope")
    assert result.exit_code == 2 and "no study 'nope'" in result.output
    result = cli("abatest", "--learner", "q", "--preset", "nope", "--trials", "1")
    assert result.exit_code == 2 and "no preset 'nope'" in result.output and "seed001" in result.output
    result = cli("abatest", "--learner", "ppo", "--preset", "seed001", "--trials", "1")
    assert result.exit_code == 2 and "no settings for learner ppo" in result.output


def test_the_built_in_preset_sets_what_it_says(cli, db_url):
    run = json.loads(
        cli(
            "abatest",
            "--learner",
            "ddqn",
            "--preset",
            "seed001",
            "--set",
            "hidden=16",
            "--trials",
            "1",
            "--max-epochs",
            "5",
            "--success-window",
            "5",
            "--json",
        ).stdout
    )
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        from capa.kb.aba_store import load_run

        learner_config = load_run(conn, run["run"])["learner_config"]
    assert learner_config["buffer"] == 2000 and learner_config["hidden"] == 16  # --set on top of the preset


def test_a_preset_for_some_of_several_learners_sets_theirs_and_says_the_others_run_with_defaults(cli, db_url):
    result = cli(
        "abatest",
        "--learner",
        "ddqn,ppo",
        "--preset",
        "seed001",
        "--trials",
        "1",
        "--max-epochs",
        "3",
        "--success-window",
        "3",
        "--json",
    )
    assert result.exit_code == 0, result.output
    assert "preset 'seed001' has no settings for ppo; it runs with the defaults" in result.stderr
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        from capa.kb.aba_store import list_runs, load_run

        configs = {r["learner"]: load_run(conn, r["id"])["learner_config"] for r in list_runs(conn)}
    from capa.rl.learners import make_config

    assert configs["ddqn"]["buffer"] == 2000  # the seed's reading
    assert configs["ppo"] == json.loads(json.dumps(asdict(make_config("ppo", {}))))  # the defaults


class Scripted(LocalExecutor):
    """The real A1 evaluation for the first settings; from the sixth on, a setting reports a
    rolling mean far below the others', which the median pruner must stop."""

    def __init__(self) -> None:
        self.calls = 0

    def evaluate(self, learner, settings, config, every, report):
        self.calls += 1
        if self.calls <= 5:
            return super().evaluate(learner, settings, config, every, report)
        for epochs in range(every, config.max_epochs + 1, every):
            if report(epochs, config.max_epochs, 1.0):
                return A1Outcome(config.trials, 0, config.max_epochs + 1, config.max_epochs, [(epochs, 1.0)], True, 0.0)
        return A1Outcome(config.trials, 0, config.max_epochs + 1, config.max_epochs, [], False, 0.0)


def test_the_median_pruner_stops_a_setting_behind_the_others(tmp_path):
    with KnowledgeBase(f"sqlite:///{tmp_path / 'p.db'}") as kb:
        spec = tune_service.TuneSpec(
            learner="pg", study="p", settings=6, trials=2, max_epochs=150, success_window=5, every=5, table1=True
        )
        summary = tune_service.tune(kb, spec, Scripted())
    states = [t["state"] for t in summary["settings_tried"]]
    assert states[:5] == ["complete"] * 5 and states[5] == "pruned"
    assert summary["settings_tried"][5]["last_report"][0] == tune_service.WARMUP_REPORTS * 5  # its first chance


def test_a1_evaluation_is_seeded_and_stops_when_asked():
    config = aba.ABAConfig(trials=2, seed=4, max_epochs=40, success_window=5)
    first, again = (evaluate_a1("q", {}, config, every=5) for _ in range(2))
    assert (first.curve, first.median_epochs) == (again.curve, again.median_epochs)
    stopped = evaluate_a1("q", {}, config, every=5, report=lambda epochs, cap, value: epochs >= 10)
    assert stopped.stopped and [e for e, _ in stopped.curve] == [5, 10]
    assert stopped.curve == first.curve[:2]


def test_tune_in_postgresql(pg_url):
    with KnowledgeBase(pg_url) as kb:
        spec = tune_service.TuneSpec(
            learner="q", study="q-pg", settings=2, trials=1, max_epochs=10, success_window=5, every=5
        )
        summary = tune_service.tune(kb, spec, LocalExecutor())
        assert len(summary["settings_tried"]) == 2 and summary["preset"] == "q-pg"
        assert [s["study"] for s in tune_service.list_studies(kb)] == ["q-pg"]


def test_kb_policy_tune_judges_on_held_out_observations_and_its_best_trains_the_policy(cli, tmp_path):
    train = tmp_path / "train.jsonl"
    assert cli("kb", "synth", "--out", str(train), "--per-task", "20").exit_code == 0
    assert cli("kb", "build", str(train), "--no-policy").exit_code == 0
    result = cli("kb", "policy", "tune", "--settings", "2", "--episodes", "20", "--every", "5", "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["preset"] == "taskset" and len(summary["settings_tried"]) == 2
    complete = [t for t in summary["settings_tried"] if t["state"] == "complete"]
    assert complete and all(0.0 <= t["value"] <= 1.0 for t in complete)
    assert summary["attrs"]["observations"] > 10
    best = summary["best"]["params"]
    assert (
        cli("kb", "build", "--retrain-policy", "--policy-preset", "taskset", "--policy-episodes", "20").exit_code == 0
    )
    config = json.loads(cli("kb", "policy", "--json").stdout)["config"]
    assert config["policy_lr"] == pytest.approx(float(best["policy_lr"]))
    assert config["hidden"] == int(best["hidden"])
    presets = json.loads(cli("tune", "presets", "--json").stdout)
    assert [p["learner"] for p in presets if p["name"] == "taskset"] == ["taskset"]


def test_kb_policy_tune_needs_labelled_observations(cli, tmp_path):
    lines = tmp_path / "few.jsonl"
    lines.write_text("".join(json.dumps({"task": "t", "keywords": ["cup", f"w{i}"]}) + "\n" for i in range(4)))
    assert cli("kb", "build", str(lines), "--no-policy").exit_code == 0
    result = cli("kb", "policy", "tune", "--settings", "1", "--episodes", "5")
    assert result.exit_code == 2 and "at least 10 labelled observations" in result.output


def test_processes_tuning_a_new_database_at_once_all_get_their_study(tmp_path):
    """Optuna makes its tables without a lock; a second process must not see a traceback. The
    processes load everything first and then start together."""
    import subprocess
    import sys

    url, go = f"sqlite:///{tmp_path / 'race.db'}", tmp_path / "go"
    KnowledgeBase(url).close()
    code = (
        "import os, sys, time, optuna; from capa.kb.base import KnowledgeBase; "
        "from capa.rl.aba.tune import storage; kb = KnowledgeBase(sys.argv[1])\n"
        "while not os.path.exists(sys.argv[3]): time.sleep(0.001)\n"
        "optuna.create_study(study_name=sys.argv[2], storage=storage(kb))"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, url, f"s{i}", str(go)], stderr=subprocess.PIPE, text=True)
        for i in range(4)
    ]
    time.sleep(8)  # all four have loaded optuna and capa
    go.touch()
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    assert [rc for rc, _ in results] == [0, 0, 0, 0], [e[-300:] for _, e in results]
    assert sorted(s.study_name for s in optuna.get_all_study_summaries(url)) == ["s0", "s1", "s2", "s3"]


def test_a_storage_that_another_process_is_creating_is_tried_again(tmp_path, monkeypatch):
    from sqlalchemy import exc

    real, calls = optuna.storages.RDBStorage, []

    def racing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:  # as the loser of the race sees it
            raise exc.OperationalError("CREATE TABLE studies", {}, Exception("table studies already exists"))
        return real(*args, **kwargs)

    monkeypatch.setattr(optuna.storages, "RDBStorage", racing)
    with KnowledgeBase(f"sqlite:///{tmp_path / 'r.db'}") as kb:
        assert tune_service.storage(kb) is not None
    assert len(calls) == 2


@pytest.mark.slow
def test_a_setting_whose_tune_was_killed_is_failed_by_the_next_run_of_its_study(cli, db_url, monkeypatch):
    """kill -9 in the middle of a setting: Optuna's heartbeat (1 s here) goes stale, and the
    next `capa tune` of the study marks that setting failed instead of leaving it running."""
    import os
    import signal
    import sqlite3
    import subprocess
    import sys

    monkeypatch.setenv("CAPA_TUNE_HEARTBEAT", "1")
    args = [
        "--learner",
        "q",
        "--study",
        "killed",
        "--trials",
        "1",
        "--max-epochs",
        "300",
        "--success-window",
        "5",
        "--every",
        "1000",
        "--settings",
        "1",
    ]
    child = subprocess.Popen(
        [sys.executable, "-c", "from capa.cli import main; main()", "--db", db_url, "tune", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=os.environ,
    )
    path = db_url.removeprefix("sqlite:///")
    try:
        deadline, beats = time.monotonic() + 120, 0
        while time.monotonic() < deadline and not beats:  # until the running setting has said it is alive
            time.sleep(0.1)
            try:
                with sqlite3.connect(path) as conn:
                    beats = conn.execute("SELECT count(*) FROM trial_heartbeats").fetchone()[0]
            except sqlite3.OperationalError:  # no tables yet
                pass
        assert beats
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert [t.state.name for t in optuna.load_study(study_name="killed", storage=db_url).trials] == ["RUNNING"]
    # Past the grace period of 3 heartbeats. SQLite's CURRENT_TIMESTAMP, which Optuna stamps beats
    # and compares them with, counts whole seconds, and staleness needs more than 3 of them: 5 s
    # of real time always reads as at least 4.
    time.sleep(5.0)
    result = cli("tune", *args, "--json")
    assert result.exit_code == 0, result.output
    assert [t["state"] for t in json.loads(result.stdout)["settings_tried"]] == ["fail", "complete"]


def test_a_decay_floor_is_never_sampled_above_its_start():
    """q's Table 1 space: lr_min <= lr and er_min <= er in every setting a study asks for
    (a floor above the start would raise the rate at the first decay)."""
    import optuna

    from capa.rl import spaces

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    params = spaces.space("q", table1=True)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=3, n_startup_trials=10))
    for _ in range(40):
        trial = study.ask()
        picked = {k: float(v) for k, v in spaces.suggest_all(params, trial).items() if k != "decay_every"}
        assert picked["lr_min"] <= picked["lr"] and picked["er_min"] <= picked["er"]
        study.tell(trial, picked["lr"] - picked["lr_min"])  # any value: TPE then models the space


def test_abatest_help_says_what_the_built_in_preset_sets(cli):
    from capa.rl.presets import BUILTIN

    text = " ".join(cli("abatest", "--help").stdout.replace("│", " ").split())  # rich boxes the help
    for learner, entry in BUILTIN["seed001"].items():
        assert f"{learner} " + " ".join(f"{k}={v}" for k, v in entry.settings.items()) in text
