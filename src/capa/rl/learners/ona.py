"""OpenNARS for Applications (ONA) as an ABA learner, driven over its `NAR shell` protocol.

One NAR process per trial (they are independent reasoners). Each step the trial's NAR gets
the discretised state as an event, then the goal `good! :|:`; an operation it executes
(`^left` / `^right`) is the action, none is the zero-force action. After the environment's
step it gets the feedback, as ONA's own cart-pole test gives it: `good. :|:` when the pole is
balanced (in the seed's two centre angle buckets, |theta| <= 0.02 rad) and `good. :|: %0%`
when not. The state is the seed's 4 buckets of the pole's angle and angular velocity, one
product term `<(t2 * w3) --> state>`; `--set state=xvtw` adds the cart's (products nest:
((x * v) * (t * w))).

Why this encoding (seeded single trials of A1; the table is in docs/reproduction.md): with all
four variables (256 state terms; an ONA concept keeps 120 implications per operation) the mean
stays at 15 steps in 150 epochs; the naive feedback - good while the pole is up
(`feedback=alive`), which rewards either action alike until the last step - learns to fail in
9 steps. With angle and angular velocity (16 terms, over which a lookup table holds the pole
for all 200 steps) and the balance feedback ONA learns: with 5 cycles a step and babbling 0.05
from about 20 to 90-100 steps per epoch within 50 epochs and 120-150 by epoch 150-300, on
each of three seeds - but not to the 195-step rule.

Protocol: one Narsese line per input; an integer N runs N more cycles and ends with the exact
line `done with N additional inference steps.`; an executed operation prints `^name executed with
args`; `*setopname k ^name` only right after start or `*reset`; motor babbling happens only
while a goal is being processed; EOF or `Test failed.` means the process died.
"""

from __future__ import annotations

import hashlib
import math
import os
import queue
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capa.errors import CapaError, InputError
from capa.rl.learners.base import LearnerDefaults

OPS = {"^left": 0, "^right": 1}  # the env's actions; no operation -> 2 (zero force)
HOW_TO_GET = ("ONA is not configured: build OpenNARS for Applications "
              "(https://github.com/opennars/OpenNARS-for-Applications, `./build.sh`) and pass --ona-bin PATH/NAR "
              "or set CAPA_ONA_BIN")


FEEDBACK = ("balance", "alive")


@dataclass(frozen=True)
class ONAConfig:
    binary: str = ""  # path to the NAR binary; --ona-bin or CAPA_ONA_BIN
    # *motorbabbling: chance of a random operation while a goal is processed (ONA's own default
    # is 0.2; 0.05 learned A1 further in the same epochs, docs/reproduction.md)
    babbling: float = 0.05
    cycles: int = 5  # extra inference cycles after each step's input (ONA's Pong test runs 5)
    state: str = "tw"  # which of the seed's bucketed variables make up the state event, in order
    # "balance": good when the pole ends the step in the seed's centre buckets (|theta| <= 0.02
    # rad), %0% when not (ONA's own cart-pole test); "alive": good while up, %0% on failure.
    feedback: str = "balance"
    timeout: float = 30.0  # seconds to wait for one answer before the process counts as hung

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timeout) and self.timeout > 0):
            raise InputError(f"--set timeout={self.timeout}: seconds, a finite number above 0")
        if self.feedback not in FEEDBACK:
            raise InputError(f"--set feedback={self.feedback}: choose from {', '.join(FEEDBACK)}")
        if not self.state or any(v not in "xvtw" for v in self.state) or len(set(self.state)) != len(self.state):
            raise InputError(f"--set state={self.state}: a subset of the letters x, v, t, w (e.g. tw)")
        if not 0 <= self.cycles <= 1_000_000 or not 0.0 <= self.babbling <= 1.0:
            raise InputError("--set cycles must be >= 0 and babbling in [0, 1]")


def binary_from(flag: str | None) -> str:
    path = flag or os.environ.get("CAPA_ONA_BIN") or ""
    if not path:
        raise InputError(HOW_TO_GET)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise InputError(f"--ona-bin {path}: not an executable file. {HOW_TO_GET}")
    return path


def bucket(value: float, edges: tuple[float, float, float]) -> int:
    """The seed's ONA discretisation: [-, e0[, [e0, e1[, [e1, e2], ]e2, -] -> 0..3."""
    lo, mid, hi = edges
    if value < lo:
        return 0
    if value < mid:
        return 1
    if value <= hi:
        return 2
    return 3


EDGES = {"x": (-0.2, 0.0, 0.2), "v": (-0.3, 0.0, 0.3), "t": (-0.02, 0.0, 0.02), "w": (-0.01, 0.0, 0.01)}


BALANCED = EDGES["t"][2]  # rad: the seed's two centre angle buckets


def product(atoms: list[str]) -> str:
    """ONA's products are binary: nest them, pairs first: ((a * b) * (c * d))."""
    while len(atoms) > 1:
        atoms = [f"({a} * {b})" for a, b in zip(atoms[::2], atoms[1::2])] + (atoms[-1:] if len(atoms) % 2 else [])
    return atoms[0]


def encode(obs: np.ndarray, variables: str = "xvtw") -> str:
    atoms = [f"{k}{bucket(float(obs['xvtw'.index(k)]), EDGES[k])}" for k in variables]
    state = product(atoms)
    if len(obs) > 4:  # InvSIG
        state = f"({state} * p{int(obs[4] > 0.5)})"
    return f"<{state} --> state>. :|:"


def feedback(next_obs: np.ndarray, terminated: bool, kind: str) -> str:
    good = not terminated and (kind == "alive" or abs(float(next_obs[2])) <= BALANCED)
    return "good. :|:" if good else "good. :|: %0%"


class NAR:
    """One NAR shell process. Its output is read by a thread into a queue, so that a process
    that stops answering is noticed (`timeout`) instead of hanging capa; its stderr goes to a
    file whose tail is quoted when it dies."""

    def __init__(self, binary: str, config: ONAConfig) -> None:
        self.stderr = tempfile.TemporaryFile()
        try:
            self.proc = subprocess.Popen([binary, "shell"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=self.stderr, text=True, bufsize=1)
        except OSError as err:
            raise CapaError(f"cannot start ONA ({binary}): {err.strerror}") from None
        self.cycles, self.timeout = config.cycles, config.timeout
        self.lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        threading.Thread(target=self._pump, daemon=True).start()
        try:
            self.send(["*volume=0", "*setopname 1 ^left", "*setopname 2 ^right",
                       f"*motorbabbling={config.babbling}"])
        except CapaError:
            self.close()
            raise

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)  # end of output

    def send(self, lines: list[str]) -> list[str]:
        """Feed `lines`, run the cycles, and return the operations executed meanwhile."""
        self.write(lines)
        return self.read()

    def write(self, lines: list[str]) -> None:
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write("\n".join(lines) + f"\n{self.cycles}\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise CapaError(f"the ONA process died (its input is closed){self._stderr_tail()}") from None

    def read(self) -> list[str]:
        ops: list[str] = []
        done = f"done with {self.cycles} additional inference steps."
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise CapaError(f"ONA did not finish its {self.cycles} cycles within {self.timeout:g} s "
                                f"(--set timeout=SECONDS){self._stderr_tail()}") from None
            if line is None or line.startswith("Test failed."):
                try:
                    self.proc.wait(timeout=2)  # its output ended: let it finish dying, for its exit code
                except subprocess.TimeoutExpired:
                    pass
                raise CapaError(f"the ONA process died (end of its output){self._stderr_tail()}")
            line = line.rstrip("\n")
            if line == done:
                return ops
            if " executed with args" in line:
                ops.append(line.split(" ", 1)[0])

    def _stderr_tail(self, chars: int = 300) -> str:
        code = self.proc.poll()
        self.stderr.seek(0, os.SEEK_END)
        size = self.stderr.tell()
        self.stderr.seek(max(0, size - chars))
        tail = self.stderr.read().decode("utf-8", "replace").strip()
        status = f"; exit code {code}" if code is not None else ""
        return f"{status}; its stderr ends: {' | '.join(tail.splitlines())}" if tail else status

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                if self.proc.stdin is not None:
                    self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout=2)  # ONA ends at the end of its input
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.stderr.close()


def provenance(binary: str) -> dict:
    """What identifies the ONA that ran: the binary's sha256, and the commit of the git checkout
    it was built in, if it sits in one."""
    digest = hashlib.sha256(Path(binary).read_bytes()).hexdigest()
    out = {"ona_binary": str(Path(binary).resolve()), "ona_sha256": digest}
    try:
        commit = subprocess.run(["git", "-C", str(Path(binary).resolve().parent), "rev-parse", "HEAD"],
                                capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            out["ona_commit"] = commit.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return out


class ONALearner(LearnerDefaults):
    name = "ona"
    zero_action = True  # no operation executed: the cart is not pushed

    def __init__(self, config: ONAConfig, trials: int, obs_dim: int, n_actions: int, seed: int) -> None:
        self.nars: list[NAR] = []
        self.config = config
        if not config.binary:
            raise InputError(HOW_TO_GET)
        try:
            for _ in range(trials):
                self.nars.append(NAR(config.binary, config))
        except CapaError:
            self.close()
            raise
        self.live = np.ones(trials, dtype=bool)  # retired trials' processes are closed
        # An operation ONA executes while it takes in the feedback is done in its view: it is
        # the trial's next action unless one executed after the next state replaces it.
        self.pending = np.full(trials, -1, dtype=np.int64)
        self.feedback_ops = 0  # how many operations came in feedback cycles

    def provenance(self) -> dict:
        return provenance(self.config.binary)

    def act(self, obs: np.ndarray) -> np.ndarray:
        # Write to every trial's NAR first, then read: the processes reason in parallel.
        live = np.flatnonzero(self.live)
        for i in live:
            self.nars[i].write([encode(obs[i], self.config.state), "good! :|:"])
        actions = np.where(self.pending >= 0, self.pending, 2)
        for i in live:
            for op in self.nars[i].read():
                if op in OPS:
                    actions[i] = OPS[op]
        self.pending[:] = -1
        return actions

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated) -> None:
        live = np.flatnonzero(self.live)
        for i in live:
            self.nars[i].write([feedback(next_obs[i], bool(terminated[i]), self.config.feedback)])
        for i in live:
            for op in self.nars[i].read():
                if op in OPS:
                    self.pending[i] = OPS[op]
                    self.feedback_ops += 1

    def end_epoch(self, done: np.ndarray) -> None:
        self.pending[done] = -1  # an epoch starts without the last one's leftover operation

    def retire(self, trials: np.ndarray) -> None:
        """These trials are finished: their reasoners stop (and stop costing time)."""
        for i in trials:
            if self.live[i]:
                self.nars[i].close()
                self.live[i] = False

    def close(self) -> None:
        for nar in self.nars:
            nar.close()

    def __del__(self) -> None:
        self.close()
