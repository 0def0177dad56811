"""A child process for the resume tests: runs an ABA experiment and signals itself (SIGKILL or
SIGTERM) just before its N-th SQL statement. Usage: aba_child.py URL LEARNER N kill|term [parts].
With `parts` the run is computed in parts of one trial (`capa.services.sweeps`), stored as each ends."""

import os
import signal
import sys

from sqlalchemy import event

from capa.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.rl import aba
from capa.services.abatest import run_and_store

CONFIG = aba.ABAConfig(condition="simple", trials=3, max_epochs=40, success_window=10, seed=3)
# A block at every epoch end, so the statements a run makes, and with them the kill points, do not
# depend on how fast the machine is; a small replay keeps DDQN's checkpoint at every epoch cheap.
EVERY_SECONDS = 0.0
OVERRIDES = {"q": {}, "ddqn": {"buffer": "1000"}}

if __name__ == "__main__":
    url, learner, kill_at, how = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    in_parts = sys.argv[5:] == ["parts"]
    kb = KnowledgeBase(url)
    seen = 0

    @event.listens_for(kb.engine, "before_cursor_execute")
    def _signal(*_args):
        global seen
        seen += 1
        if seen == kill_at:
            os.kill(os.getpid(), signal.SIGKILL if how == "kill" else signal.SIGTERM)

    try:
        if in_parts:
            from capa.services import sweeps
            from capa.services.executors import LocalExecutor

            sweeps.run_all(kb, [sweeps.Sweep(learner, OVERRIDES[learner], CONFIG, part_trials=1)], LocalExecutor())
        else:
            run_and_store(kb, learner, CONFIG, OVERRIDES[learner], every_seconds=EVERY_SECONDS)
    except CapaError as err:
        print(err, file=sys.stderr)
        sys.exit(err.exit_code)
