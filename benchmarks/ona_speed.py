"""Where an ONA step's time goes: capa's writing, ONA's own work, capa's reading and parsing.

One trial of A1 (the real cart-pole, the real NAR binary) is stepped through capa's ONA
learner for `--steps` steps; every byte capa sends is kept. Two windows of `--window` steps are
timed: at the start of A1 and from step `--late` on (ONA's memory has grown by then). For each
window the step's wall time is split into capa's write, the wait for ONA's answer, capa's
parse of it, and the rest (the environment, the encoding). Then ONA's own shell is fed the
same lines from a file (`NAR shell < transcript`, its output to /dev/null): the time it takes
for a window's lines is ONA's speed limit on this machine, what a step costs with no capa at
all. The gap between the wall time and that limit is what capa adds. CPU seconds are counted
too (capa's process, and the NAR's from /proc), as they hold on a loaded machine where wall
times do not.

    CAPA_ONA_BIN=PATH/NAR python benchmarks/ona_speed.py [--steps 12000] [--window 2000] [--late 10000]
        [--set cycles=5 feedback_cycles=5 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time

import numpy as np

from capa.rl.envs import CartPoleABAVector
from capa.rl.learners import make_config, make_learner
from capa.rl.learners.base import step
from capa.rl.learners.ona import narsese_text


def ona_cpu(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux's /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def drive(binary: str, settings: dict[str, str], steps: int, marks: list[int], transcript) -> dict:
    """Step one A1 trial; at each step in `marks` note the clock, the NAR's counters and the
    transcript's length."""
    env = CartPoleABAVector(1, zero_action=True)
    obs, _ = env.reset(seed=[0])
    learner = make_learner("ona", make_config("ona", {"binary": binary, **settings}), 1, 4, 3, seed=0)
    nar = learner.nars[0]
    transcript.write(narsese_text(nar.setup))  # the replay names the operations too
    nar.transcript = transcript
    at: dict[int, dict] = {}
    epochs: list[int] = []
    length = 0
    try:
        for t in range(steps + 1):
            if t in marks:
                transcript.flush()
                at[t] = {
                    "clock": time.perf_counter(),
                    "bytes": transcript.tell(),
                    "capa_cpu": time.process_time(),
                    "ona_cpu": ona_cpu(nar.proc.pid),
                    **nar.seconds,
                }
            if t == steps:
                break
            obs, _, _, _, done = step(learner, env, obs)
            length += 1
            if done.any():
                learner.end_epoch(done)
                epochs.append(length)
                length = 0
    finally:
        learner.close()
    return {"at": at, "epochs": epochs}


def replay(binary: str, transcript: str, upto: int) -> tuple[float, float]:
    """Seconds (wall, CPU) ONA's own shell takes for the first `upto` bytes of the transcript."""
    with tempfile.NamedTemporaryFile() as part:
        with open(transcript, "rb") as whole:
            part.write(whole.read(upto))
        part.flush()
        with open(part.name, "rb") as feed:
            began = time.perf_counter()
            proc = subprocess.Popen([binary, "shell"], stdin=feed, stdout=subprocess.DEVNULL)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = status
            return time.perf_counter() - began, usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--binary", default=os.environ.get("CAPA_ONA_BIN", ""))
    parser.add_argument("--steps", type=int, default=12_000)
    parser.add_argument("--window", type=int, default=2_000)
    parser.add_argument("--late", type=int, default=10_000)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="ONAConfig settings")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not args.binary:
        raise SystemExit("ONA is not configured: pass --binary PATH/NAR or set CAPA_ONA_BIN")
    settings = dict(kv.split("=", 1) for kv in args.set)
    # From step 1: the first step compiles the environment's stepping.
    windows = {"start of A1": (1, 1 + args.window), f"after {args.late} steps": (args.late, args.late + args.window)}
    marks = sorted({m for w in windows.values() for m in w})
    with tempfile.NamedTemporaryFile(suffix=".nal") as transcript:
        ran = drive(args.binary, settings, max(marks), marks, transcript)
        transcript.flush()
        rows = []
        for name, (a, b) in windows.items():
            start, end = ran["at"][a], ran["at"][b]
            n = b - a
            ms = {k: 1e3 * (end[k] - start[k]) / n for k in ("clock", "write", "wait", "parse", "capa_cpu", "ona_cpu")}
            (wall_b, cpu_b), (wall_a, cpu_a) = (
                replay(args.binary, transcript.name, end["bytes"]),
                replay(args.binary, transcript.name, start["bytes"]),
            )
            alone, alone_cpu = 1e3 * (wall_b - wall_a) / n, 1e3 * (cpu_b - cpu_a) / n
            rows.append(
                {
                    "window": name,
                    "steps": n,
                    "wall_ms": ms["clock"],
                    "write_ms": ms["write"],
                    "wait_ms": ms["wait"],
                    "parse_ms": ms["parse"],
                    "rest_ms": ms["clock"] - ms["write"] - ms["wait"] - ms["parse"],
                    "ona_alone_ms": alone,
                    "capa_share": 1 - alone / ms["clock"],
                    "capa_cpu_ms": ms["capa_cpu"],
                    "ona_cpu_ms": ms["ona_cpu"],
                    "ona_alone_cpu_ms": alone_cpu,
                    "steps_per_s": 1e3 / ms["clock"],
                    "ona_alone_steps_per_s": 1e3 / alone,
                }
            )
    epochs = ran["epochs"]
    summary = {
        "settings": settings,
        "epochs": len(epochs),
        "mean_epoch_last_20": float(np.mean(epochs[-20:])) if epochs else None,
        "windows": rows,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(
        f"ONA {args.binary}, settings {settings or 'default'}: {len(epochs)} epochs in {max(marks)} steps, "
        f"mean of the last 20 {summary['mean_epoch_last_20']}"
    )
    print(
        f"{'window':<22}{'wall ms':>9}{'write':>8}{'wait':>8}{'parse':>8}{'rest':>8}{'ONA alone':>11}"
        f"{'capa share':>12}{'steps/s':>9}{'limit':>8}"
    )
    for r in rows:
        print(
            f"{r['window']:<22}{r['wall_ms']:>9.3f}{r['write_ms']:>8.3f}{r['wait_ms']:>8.3f}{r['parse_ms']:>8.3f}"
            f"{r['rest_ms']:>8.3f}{r['ona_alone_ms']:>11.3f}{r['capa_share']:>12.1%}{r['steps_per_s']:>9.0f}"
            f"{r['ona_alone_steps_per_s']:>8.0f}"
        )
    print(f"\n{'CPU ms a step':<22}{'capa':>9}{'NAR':>8}{'NAR alone':>11}")
    for r in rows:
        print(f"{r['window']:<22}{r['capa_cpu_ms']:>9.3f}{r['ona_cpu_ms']:>8.3f}{r['ona_alone_cpu_ms']:>11.3f}")


if __name__ == "__main__":
    main()
