"""A child process for the resume tests: runs an ABA experiment and signals itself (SIGKILL or
SIGTERM) just before its N-th SQL statement. Usage: aba_child.py URL LEARNER N kill|term [parts].
With `parts` the run is computed in parts of one trial (`capa.rl.aba.sweeps`), stored as each ends.

`forked(...)` runs the same child by forking the test process, which has torch and capa imported
already: a kill then costs the run, not two seconds of imports. Only for learners that run in
numpy (Q): torch's thread pools do not survive a fork, so torch learners use the script."""

from __future__ import annotations

import os
import signal
import sys
import traceback

from sqlalchemy import event

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.rl.aba import experiment as aba
from capa.rl.aba.runs import run_and_store

CONFIG = aba.ABAConfig(condition="simple", trials=3, max_epochs=40, success_window=10, seed=3)
# A block at every epoch end, so the statements a run makes, and with them the kill points, do not
# depend on how fast the machine is; a small replay keeps DDQN's checkpoint at every epoch cheap.
EVERY_SECONDS = 0.0
OVERRIDES: dict[str, dict[str, str]] = {"q": {}, "ddqn": {"buffer": "1000"}}
NUMPY_LEARNERS = ("q",)


def run(url: str, learner: str, kill_at: int, how: str, in_parts: bool = False) -> int:
    """The child's work; returns its exit code if the signal did not end it first."""
    kb = KnowledgeBase(url)
    seen = [0]

    @event.listens_for(kb.engine, "before_cursor_execute")
    def _signal(*_args):
        seen[0] += 1
        if seen[0] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL if how == "kill" else signal.SIGTERM)

    try:
        if in_parts:
            from capa.rl.aba import sweeps
            from capa.rl.aba.executors import LocalExecutor

            sweeps.run_all(kb, [sweeps.Sweep(learner, OVERRIDES[learner], CONFIG, part_trials=1)], LocalExecutor())
        else:
            run_and_store(kb, learner, CONFIG, OVERRIDES[learner], every_seconds=EVERY_SECONDS)
    except CapaError as err:
        print(err, file=sys.stderr)
        return err.exit_code
    return 0


def forked(url: str, learner: str, kill_at: int, how: str, in_parts: bool = False) -> int:
    """`run` in a forked child; its exit code as `subprocess` gives it (-9 for SIGKILL)."""
    assert learner in NUMPY_LEARNERS, f"{learner} uses torch: run the script instead"
    pid = os.fork()
    if pid == 0:  # the child: never return into the test process's stack
        code = 1
        try:
            code = run(url, learner, kill_at, how, in_parts)
        except BaseException:
            traceback.print_exc()
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


if __name__ == "__main__":
    sys.exit(run(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5:] == ["parts"]))
