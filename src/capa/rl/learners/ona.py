"""OpenNARS for Applications (ONA) as an ABA learner, driven over its `NAR shell` protocol.

One NAR process per trial (they are independent reasoners). Each step the trial's NAR gets
the state as an event, then the goal `good! :|:`; an operation it executes (`^left` /
`^right`) is the action, none is the zero-force action. After the environment's step it gets
the feedback (`capa.rl.learners.ona_narsese`: the encodings and the feedback, and why). The
last step's feedback and the next step's state go in one write and are answered in one read:
ONA gets the same lines in the same order as from two exchanges a step, with half the pipe
round trips.

Why the defaults (the runs are in docs/reproduction.md, "ONA"): the seed's buckets of angle
and angular velocity (16 terms); all four variables (256 terms), a finer grid (48) and the
signs-only relational terms (4) learned nothing in 150-300 epochs. Five inference cycles after
the state and five after the feedback: more cycles, or ONA's clock moved on between steps
(`gap`), make a step cheaper but learn less; none after the feedback makes a step 13 times
dearer (one step's events are then combined with the next's).

Protocol: one Narsese line per input; an integer N runs N more cycles and ends with the exact
line `done with N additional inference steps.`; an executed operation prints `^name executed with
args`; `*setopname k ^name` only right after start or `*reset`; motor babbling happens only
while a goal is being processed; EOF or `Test failed.` means the process died. ONA's clock moves
1 for each input and executed operation and N for N cycles (`NAR.time` counts it).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import select
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from capa.core.errors import CapaError, InputError
from capa.rl.learners.base import LearnerDefaults
from capa.rl.learners.ona_narsese import ENCODINGS, FEEDBACK, encode, feedback

OPS = {"^left": 0, "^right": 1}  # the env's actions; no operation -> 2 (zero force)
HOW_TO_GET = (
    "ONA is not configured: build OpenNARS for Applications "
    "(https://github.com/opennars/OpenNARS-for-Applications, `./build.sh`) and pass --ona-bin PATH/NAR "
    "or set CAPA_ONA_BIN"
)


@dataclass(frozen=True)
class ONAConfig:
    binary: str = ""  # path to the NAR binary; --ona-bin or CAPA_ONA_BIN
    # *motorbabbling: chance of a random operation while a goal is processed (ONA's own default
    # is 0.2; 0.05 learned A1 further in the same epochs, docs/reproduction.md)
    babbling: float = 0.05
    cycles: int = 5  # extra inference cycles after each step's state and goal (ONA's Pong test runs 5)
    feedback_cycles: int = 5  # extra inference cycles after each step's feedback
    # ONA's clock skips this many steps after each step's feedback (*currenttime=): one step's
    # events then lie beyond the distance over which ONA combines events into sequences, as more
    # cycles would put them, without the cycles' cost (docs/reproduction.md, ONA's speed).
    gap: int = 0
    # *decisionthreshold: the desire an operation needs to be executed; 0 keeps ONA's own (0.501)
    decision_threshold: float = 0.0
    encoding: str = "buckets"  # buckets (the seed's), fine, relational or banded: capa.rl.learners.ona_narsese
    state: str = "tw"  # buckets: which of the seed's bucketed variables make up the state event, in order
    # "balance": good when the pole ends the step in the seed's centre buckets (|theta| <= 0.02
    # rad), %0% when not (ONA's own cart-pole test); "alive": good while up, %0% on failure.
    feedback: str = "balance"
    timeout: float = 30.0  # seconds to wait for one answer before the process counts as hung

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timeout) and self.timeout > 0):
            raise InputError(f"--set timeout={self.timeout}: seconds, a finite number above 0")
        if self.feedback not in FEEDBACK:
            raise InputError(f"--set feedback={self.feedback}: choose from {', '.join(FEEDBACK)}")
        if self.encoding not in ENCODINGS:
            raise InputError(f"--set encoding={self.encoding}: choose from {', '.join(ENCODINGS)}")
        if not self.state or any(v not in "xvtw" for v in self.state) or len(set(self.state)) != len(self.state):
            raise InputError(f"--set state={self.state}: a subset of the letters x, v, t, w (e.g. tw)")
        if (
            not all(0 <= n <= 1_000_000 for n in (self.cycles, self.feedback_cycles, self.gap))
            or not 0.0 <= self.babbling <= 1.0
        ):
            raise InputError("--set cycles, feedback_cycles and gap must be >= 0 and babbling in [0, 1]")
        if not 0.0 <= self.decision_threshold < 1.0:
            raise InputError("--set decision_threshold: in [0, 1[ (0 keeps ONA's own)")


def narsese_text(blocks: list[tuple[list[str], int]]) -> bytes:
    """What the shell is sent for these blocks: each block's lines, then its cycle count."""
    return "".join("\n".join(lines) + f"\n{cycles}\n" for lines, cycles in blocks).encode()


def binary_from(flag: str | None) -> str:
    path = flag or os.environ.get("CAPA_ONA_BIN") or ""
    if not path:
        raise InputError(HOW_TO_GET)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise InputError(f"--ona-bin {path}: not an executable file. {HOW_TO_GET}")
    return path


class NAR:
    """One NAR shell process, spoken to in batches: `write` sends blocks of lines, each block
    followed by its cycle count, and `read` collects each block's executed operations up to its
    `done with N additional inference steps.` line. Its output is read straight from the pipe
    (one `select` and one `os.read` per step while ONA answers quickly), so that a process that
    stops answering is noticed (`timeout`) instead of hanging capa; its stderr goes to a file
    whose tail is quoted when it dies. `seconds` adds up where a step's time goes (write, wait
    for ONA, parse: benchmarks/ona_speed.py); `transcript`, when set, gets every byte sent."""

    def __init__(self, binary: str, config: ONAConfig) -> None:
        self.stderr = tempfile.TemporaryFile()
        try:
            self.proc = subprocess.Popen(
                [binary, "shell"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.stderr, bufsize=0
            )
        except OSError as err:
            raise CapaError(f"cannot start ONA ({binary}): {err.strerror}") from None
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.into, self.out = self.proc.stdin.fileno(), self.proc.stdout.fileno()
        self.cycles, self.timeout = config.cycles, config.timeout
        self.buffer = b""
        # ONA's clock: +1 for each Narsese input and executed operation, +N for N cycles;
        # *currenttime= sets it
        self.time = 1
        # the done lines still to come, in order, each with whether its operations move the clock
        self.expected: list[tuple[bytes, bool]] = []
        self.seconds = {"write": 0.0, "wait": 0.0, "parse": 0.0}
        self.transcript: BinaryIO | None = None
        setup = ["*volume=0", "*setopname 1 ^left", "*setopname 2 ^right", f"*motorbabbling={config.babbling}"]
        if config.decision_threshold:
            setup.append(f"*decisionthreshold={config.decision_threshold}")
        self.setup = [(setup, self.cycles)]
        try:
            self.send(setup)
        except CapaError:
            self.close()
            raise

    def send(self, lines: list[str]) -> list[str]:
        """Feed `lines`, run the cycles, and return the operations executed meanwhile."""
        self.write([(lines, self.cycles)])
        return self.read()[0]

    def write(self, blocks: list[tuple[list[str], int]]) -> None:
        began = time.perf_counter()
        sets = [any(line.startswith("*currenttime=") for line in lines) for lines, _ in blocks]
        for k, (lines, cycles) in enumerate(blocks):
            for line in lines:
                if line.startswith("*currenttime="):
                    self.time = int(line.split("=", 1)[1])
                elif not line.startswith("*"):
                    self.time += 1
            self.time += cycles
            # An executed operation is an event too (+1 on ONA's clock), unless a later block of
            # this write sets the clock anyway.
            self.expected.append((f"done with {cycles} additional inference steps.\n".encode(), not any(sets[k + 1 :])))
        text = narsese_text(blocks)
        try:
            view = memoryview(text)
            while view:
                view = view[os.write(self.into, view) :]
        except OSError:
            raise CapaError(f"the ONA process died (its input is closed){self._stderr_tail()}") from None
        if self.transcript is not None:
            self.transcript.write(text)
        self.seconds["write"] += time.perf_counter() - began

    def read(self) -> list[list[str]]:
        """Each written block's executed operations (`^left`, ...), in the order they ran."""
        blocks: list[list[str]] = []
        began = time.perf_counter()
        deadline = began + self.timeout
        waited = 0.0
        while self.expected:
            done, counts = self.expected[0]
            at = self.buffer.find(done)
            if at < 0:
                if b"Test failed." in self.buffer:
                    self._died()
                wait_from = time.perf_counter()
                ready, _, _ = select.select([self.out], [], [], max(0.0, deadline - wait_from))
                if not ready:
                    raise CapaError(
                        f"ONA did not finish its {self.cycles} cycles within {self.timeout:g} s "
                        f"(--set timeout=SECONDS){self._stderr_tail()}"
                    )
                chunk = os.read(self.out, 1 << 16)
                waited += time.perf_counter() - wait_from
                if not chunk:
                    self._died()
                self.buffer += chunk
                continue
            head, self.buffer = self.buffer[:at], self.buffer[at + len(done) :]
            self.expected.pop(0)
            ops = (
                [line.split(b" ", 1)[0].decode() for line in head.split(b"\n") if b" executed with args" in line]
                if b" executed with args" in head
                else []
            )
            self.time += len(ops) if counts else 0
            blocks.append(ops)
        self.seconds["wait"] += waited
        self.seconds["parse"] += time.perf_counter() - began - waited
        return blocks

    def _died(self) -> None:
        try:
            self.proc.wait(timeout=2)  # its output ended: let it finish dying, for its exit code
        except subprocess.TimeoutExpired:
            pass
        raise CapaError(f"the ONA process died (end of its output){self._stderr_tail()}")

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
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.stderr.close()


@functools.lru_cache(maxsize=8)
def footprint(binary: str, stamp: tuple[int, int] = (0, 0)) -> int:
    """Bytes one NAR process holds: ONA allocates and clears its whole memory (concepts, event
    queues) when it starts, so the peak resident size of a shell that starts and ends at once is
    what each trial's reasoner takes (1.2 GB for the default build, which keeps 4 096 concepts).
    `stamp` (size, mtime) measures a rebuilt binary again."""
    try:
        proc = subprocess.Popen(
            [binary, "shell"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
    except OSError:
        return 0  # starting it for the run says why
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = status
    return usage.ru_maxrss * 1024  # Linux counts kilobytes


def provenance(binary: str) -> dict:
    """What identifies the ONA that ran: the binary's sha256, and the commit of the git checkout
    it was built in, if it sits in one."""
    digest = hashlib.sha256(Path(binary).read_bytes()).hexdigest()
    out = {"ona_binary": str(Path(binary).resolve()), "ona_sha256": digest}
    try:
        commit = subprocess.run(
            ["git", "-C", str(Path(binary).resolve().parent), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if commit.returncode == 0:
            out["ona_commit"] = commit.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return out


class ONALearner(LearnerDefaults):
    name = "ona"
    zero_action = True  # no operation executed: the cart is not pushed
    memory_hint = (
        "lower --trials: each trial is a NAR process of the size ONA was built with, CONCEPTS_MAX in its src/Config.h"
    )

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
        # Each step is one exchange with each NAR: the last step's feedback (and its cycles) and
        # this step's state and goal (and theirs) go in one write; the answer is read once. ONA
        # gets the same lines in the same order as two exchanges a step would give it.
        self.unsent: list[str | None] = [None] * trials
        # An operation ONA executes while it takes in the feedback is done in its view: it is
        # the trial's next action unless one executed after the next state replaces it - but
        # not across the end of an epoch.
        self.epoch_ended = np.zeros(trials, dtype=bool)
        self.feedback_ops = 0  # how many operations came in feedback cycles

    @classmethod
    def least_memory(cls, config: ONAConfig, trials: int, obs_dim: int, n_actions: int) -> int:
        if not config.binary:
            return 0
        try:
            st = os.stat(config.binary)
        except OSError:
            return 0
        return trials * footprint(config.binary, (st.st_size, st.st_mtime_ns))

    def provenance(self) -> dict:
        return provenance(self.config.binary)

    def act(self, obs: np.ndarray) -> np.ndarray:
        # Write to every trial's NAR first, then read: the processes reason in parallel.
        c = self.config
        live = np.flatnonzero(self.live)
        for i in live:
            nar, told = self.nars[i], self.unsent[i]
            sent = [([told], c.feedback_cycles)] if told is not None else []
            skip = [f"*currenttime={nar.time + c.feedback_cycles + 1 + c.gap}"] if c.gap and told is not None else []
            sent.append((skip + [encode(obs[i], c.state, c.encoding), "good! :|:"], c.cycles))
            nar.write(sent)
        actions = np.full(len(self.live), 2, dtype=np.int64)
        for i in live:
            answers = self.nars[i].read()
            if self.unsent[i] is not None:
                fed = [OPS[op] for op in answers.pop(0) if op in OPS]
                self.feedback_ops += len(fed)
                if fed and not self.epoch_ended[i]:
                    actions[i] = fed[-1]
                self.unsent[i] = None
            chosen = [OPS[op] for op in answers[0] if op in OPS]
            if chosen:
                actions[i] = chosen[-1]
        self.epoch_ended[:] = False
        return actions

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        for i in np.flatnonzero(self.live):
            self.unsent[i] = feedback(next_obs[i], bool(terminated[i]), self.config.feedback)

    def end_epoch(self, done: np.ndarray) -> None:
        self.epoch_ended |= done  # an epoch starts without the last one's leftover operation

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
