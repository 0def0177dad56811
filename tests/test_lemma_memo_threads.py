"""The lemma memo learnt in a worker thread is saved at exit and found by the next process
(issue 28, part 4): its read connection is opened by whichever thread normalises first (capa
serve's and ingest's workers) and closed by the main thread at exit."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import sys, threading
from capa.kb import lemma_memo
words = sys.argv[1:]
out = {}
def work():
    for w in words:
        out[w] = lemma_memo.lemma(w)
t = threading.Thread(target=work)
t.start(); t.join()
print(",".join(out[w] for w in words))
"""

PEEK = """
import sys
from capa.kb.lemma_memo import LemmaMemo, memo_path
memo = LemmaMemo(memo_path())
print(",".join(str(memo._stored(w)) for w in sys.argv[1:]))
"""


def _python(code: str, *args: str, cache) -> subprocess.CompletedProcess:
    env = {**os.environ, "CAPA_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=120)


def test_lemmas_learnt_in_a_worker_thread_reach_the_next_process(tmp_path):
    first = _python(SCRIPT, "cups", "walking", cache=tmp_path)  # makes the memo file
    assert first.returncode == 0 and first.stderr == "", first.stderr
    # Now the memo exists: the worker thread opens it to read, and learns new words besides.
    second = _python(SCRIPT, "cups", "zebras", "mice", cache=tmp_path)
    assert second.returncode == 0 and "Traceback" not in second.stderr and "Exception ignored" not in second.stderr
    assert second.stdout.strip() == "cup,zebra,mouse"
    peek = _python(PEEK, "cups", "zebras", "mice", cache=tmp_path)
    assert peek.stdout.strip() == "cup,zebra,mouse"  # saved at exit, from the thread's connection
