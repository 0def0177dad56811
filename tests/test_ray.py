"""The Ray executor: a real Ray cluster computes, this process stores.

With CAPA_TEST_RAY_ADDRESS set (.ci/run starts a head on 127.0.0.1) the tests submit to that
cluster; otherwise to a local one of two CPUs started here.
"""

from __future__ import annotations

import json
import os
import time

import pytest

from capa.kb import aba_store
from capa.kb.base import KnowledgeBase
from capa.rl.aba import experiment as aba
from capa.rl.aba.executors import EXIT_ONCE_ENV
from capa.rl.aba.parts import evaluate_a1

pytestmark = pytest.mark.slow  # Ray clusters started and stopped: `-m "not slow"` leaves them out

ray = pytest.importorskip("ray")

SMALL = ["--trials", "4", "--max-epochs", "30", "--success-window", "5", "--seed", "2"]


@pytest.fixture(scope="module")
def cluster():
    address = os.environ.get("CAPA_TEST_RAY_ADDRESS")
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield address
    ray.shutdown()


def outcome(run: dict) -> dict:
    return {k: run[k] for k in ("epoch_steps", "success", "start_step", "events", "steps", "status")}


def _runs(db_url: str) -> list[dict]:
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        return [aba_store.load_run(conn, r["id"]) for r in aba_store.list_runs(conn)]


def test_the_ray_executor_gives_the_local_executors_results(cli, db_url, cluster):
    for executor in ("local", "ray"):
        result = cli(
            "abatest",
            "--learner",
            "ddqn",
            "--condition",
            "simple,invsig",
            "--part-trials",
            "1",
            "--executor",
            executor,
            *SMALL,
            "--trials",
            "2",  # two parts a condition, as four trials in parts of two would be, at half the work
            "--json",
        )
        assert result.exit_code == 0, result.output
    runs = _runs(db_url)
    assert len(runs) == 4 and all(r["status"] == "done" for r in runs)
    local, remote = runs[:2], runs[2:]
    assert [(r["learner"], r["condition"]) for r in local] == [(r["learner"], r["condition"]) for r in remote]
    assert [outcome(r) for r in local] == [outcome(r) for r in remote]
    assert {r["config"]["executor"] for r in remote} == {"ray"}


def test_a_worker_that_dies_is_retried_and_its_part_stored_once(cli, db_url, cluster, tmp_path, monkeypatch):
    marker = tmp_path / "died"
    assert cli("abatest", "--learner", "q", "--part-trials", "2", *SMALL).exit_code == 0
    monkeypatch.setenv(EXIT_ONCE_ENV, str(marker))
    result = cli("abatest", "--learner", "q", "--part-trials", "2", "--executor", "ray", *SMALL, "--json")
    assert result.exit_code == 0, result.output
    assert marker.exists()  # a worker did exit mid-part
    local, remote = _runs(db_url)
    assert outcome(remote) == outcome(local)
    with KnowledgeBase(db_url) as kb, kb.begin() as conn:
        assert aba_store.stored_parts(conn, remote["id"]) == {0: 2, 2: 2}


def test_an_address_that_does_not_answer_is_one_error_within_seconds_and_nothing_is_stored(cli, db_url):
    began = time.monotonic()
    result = cli("abatest", "--learner", "q", "--executor", "ray", "--ray-address", "127.0.0.1:9", *SMALL)
    assert result.exit_code == 2 and "no Ray cluster answers at 127.0.0.1:9" in result.output
    assert time.monotonic() - began < 10
    assert _runs(db_url) == []
    result = cli("tune", "--learner", "q", "--executor", "ray", "--ray-address", "not an address")
    assert result.exit_code == 2 and "expected HOST:PORT" in result.output


def test_tune_on_ray_scores_each_setting_as_the_local_evaluation_does(cli, db_url, cluster):
    result = cli(
        "tune",
        "--learner",
        "q",
        "--table1",
        "--settings",
        "3",
        "--trials",
        "2",
        "--max-epochs",
        "20",
        "--success-window",
        "5",
        "--every",
        "5",
        "--executor",
        "ray",
        "--json",
    )
    assert result.exit_code == 0, result.output
    tried = json.loads(result.stdout)["settings_tried"]
    assert len(tried) == 3
    config = aba.ABAConfig(trials=2, max_epochs=20, success_window=5)
    complete = [t for t in tried if t["state"] == "complete"]
    assert complete  # a setting the pruner stopped proves nothing; at least one ran to the end
    for t in complete:
        here = evaluate_a1("q", {k: str(v) for k, v in t["params"].items()}, config, every=5)
        assert here.value == pytest.approx(t["value"])


def test_ray_workers_compute_at_the_priority_asked(cluster):
    """Ray starts its workers at nice 15-19, and on a node shared with other work they starve
    (issue 32: 2 workers got 1.05 cores); a task goes to the nice `--ray-nice` asks (0)."""
    from capa.rl.aba.executors import at_priority

    task = ray.remote(at_priority)
    if os.geteuid() == 0:  # raising priority needs the privilege; CI runs as root
        assert ray.get(task.remote(0)) == 0
    assert ray.get(task.remote(19)) == 19  # lowering it never does


def test_a_head_that_stops_answering_interrupts_the_driver_with_the_reason(monkeypatch):
    """Ray waits 60 s for a lost head and then ends the process with its own line only; the
    watch interrupts the driver (which may wait inside Ray) after LOST_SECONDS with a reason
    the CLI prints, and the runs are marked interrupted on the way out (issue 32)."""
    import signal
    import socket

    from capa.core.errors import Interruption
    from capa.rl.aba import executors

    monkeypatch.setattr(executors, "LOST_SECONDS", 1.0)
    # As in a fresh `capa` process: Ctrl-C raises KeyboardInterrupt (a test before may have
    # left another handler).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    head = socket.create_server(("127.0.0.1", 0))
    address = f"127.0.0.1:{head.getsockname()[1]}"
    try:
        with executors.HeadWatch(address) as watch:
            time.sleep(1.5)
            assert not watch.lost and watch.answers()  # answering: nothing happens
            head.close()
            with pytest.raises(KeyboardInterrupt):
                time.sleep(10)  # as a driver waiting inside Ray
        assert watch.lost and Interruption.reason.startswith(f"the Ray head at {address} stopped answering")
    finally:
        Interruption.reason = None
        head.close()
        signal.signal(signal.SIGINT, previous)


@pytest.mark.skipif(
    not os.environ.get("CAPA_TEST_RAY_ADDRESS") or not os.environ.get("RAY_AUTH_TOKEN_PATH"),
    reason="needs the head .ci/run starts, which checks an authentication token",
)
def test_a_head_that_refuses_the_token_is_one_error_and_nothing_is_stored(tmp_path):
    """Run in a fresh process: this one may already hold a connection made with the right token."""
    import secrets
    import subprocess
    import sys

    wrong = tmp_path / "auth_token"
    wrong.write_text(secrets.token_hex(32) + "\n")
    wrong.chmod(0o600)
    url = f"sqlite:///{tmp_path / 'capa.db'}"
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            "from capa.cli import main; main()",
            "--db",
            url,
            "abatest",
            "--learner",
            "q",
            "--executor",
            "ray",
            "--ray-address",
            os.environ["CAPA_TEST_RAY_ADDRESS"],
            *SMALL,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "RAY_AUTH_TOKEN_PATH": str(wrong)},
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "cannot join the Ray cluster" in errors[0] and "token" in errors[0].lower()
    assert _runs(url) == []


def test_a_lost_progress_board_costs_the_progress_not_the_run(cluster):
    """The board only carries progress: its actor dying (a worker killed, a node paused) must
    not fail a run that has been computing for hours; the parts come back as the local
    executor computes them."""
    from capa.rl.aba.executors import LocalExecutor, RayExecutor
    from capa.rl.aba.parts import Part

    config = aba.ABAConfig(trials=2, max_epochs=20, success_window=5, seed=4)
    parts = [Part("q", {}, config, 0, 1), Part("q", {}, config, 1, 1)]
    executor = RayExecutor()
    ray.kill(executor.board)
    seen: list[tuple[int, int]] = []
    on_ray = dict(executor.run_parts(parts, lambda done, total: seen.append((done, total))))
    local = dict(LocalExecutor().run_parts(parts, lambda done, total: None))
    assert sorted(on_ray) == [0, 1] and executor._board_lost
    assert [r.logs for _, r in sorted(on_ray.items())] == [r.logs for _, r in sorted(local.items())]
    assert seen and seen[-1][0] > 0  # progress still moves as parts finish
