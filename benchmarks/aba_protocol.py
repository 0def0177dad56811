"""The full ABA protocol of seed 001 and its wall time: every learner (ONA with 10 trials when
its binary is configured, or with `--with-ona`), 30 trials, the three conditions, plus the seed's FixedEPOCH sweep of
B's length for the actor-critic.

All runs go into one database (read them back with `capa --db DB abatest report RUN...`), the
jobs spread over `--workers` processes, longest first. Prints the wall time beside the
protocol's FLOP floor (`aba_floor.py`: the learners' matrix products at this machine's rate),
each run's seconds, and a Markdown table of the results; writes Fig. 2-style plots (one per
condition, all learners on one x scale) and Fig. 6 (the sweep) to `--out`.

    python benchmarks/aba_protocol.py [--db protocol.db] [--workers 2] [--out docs/aba]
    python benchmarks/aba_protocol.py --ona-bin /path/to/NAR --learners ona   # ONA alone, 10 trials
    python benchmarks/aba_protocol.py --with-ona                            # every learner, ONA too
    python benchmarks/aba_protocol.py --learners capa --with-stored   # add one learner to a stored protocol
    python benchmarks/aba_protocol.py --executor ray [--ray-address HOST:PORT] [--speedup]

`--executor ray` computes the runs on a Ray cluster (a local one of `--workers` CPUs when no
address is given) and stores them here; `--speedup` first times the same parts of one run on a
local Ray cluster of 1 worker and of 2 and prints the ratio (the goal: at least 1.8).

`--with-stored` puts the latest stored run of every other (learner, condition, B length) in
the database beside this batch's in the table and the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from aba_floor import floor, print_floor  # this folder: the script's own directory is on sys.path

from capa.core.config import db_url
from capa.kb.aba_store import list_runs, load_run
from capa.kb.base import KnowledgeBase
from capa.rl.aba import experiment as aba
from capa.rl.aba import report, sailon, sweeps
from capa.rl.aba.runs import run_parallel

# Rough cost per trial-step, to start the slow runs first (network learners update per step).
COST = {"capa": 5, "ddqn": 4, "ac": 4, "ppo": 2, "pg": 1, "q": 1, "ona": 8}
ORDER = ("q", "pg", "ddqn", "ac", "ppo", "ona", "capa")


def fmt(value, digits=0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(runs: list[dict]) -> str:
    """One row per run: each phase's trials that met the rule and the median [IQR] of their
    epochs-to-success (">cap" when fewer than half did), then B/A1 and A2/A1."""
    lines = [
        "| learner | condition | A1 | B | A2 | B/A1 | A2/A1 | run s |",
        "| --- | --- | --- | --- | --- | ---: | ---: | ---: |",
    ]
    order = {name: i for i, name in enumerate(ORDER)}
    runs = sorted(
        runs, key=lambda r: (order.get(r["learner"], 9), aba.CONDITIONS.index(r["condition"]), r["config"]["b_epochs"])
    )
    for run in runs:
        cond = run["condition"] + (f" B={run['config']['b_epochs']}" if run["condition"] == "fixedepoch" else "")
        rows = {row["phase"]: row for row in report.summary(run)}

        def cell(row) -> str:
            head = f"{row['reached']}/{row['trials']}, {report.epochs_text(row['median'], row['cap'], 0)}"
            if row["median"] is None:
                return head
            q1, q3 = (report.epochs_text(row[q], row["cap"], 0) for q in ("q1", "q3"))
            return f"{head} [{q1} to {q3}]"

        lines.append(
            f"| {run['learner']} | {cond} | {cell(rows['A1'])} | {cell(rows['B'])} | {cell(rows['A2'])} | "
            f"{fmt(rows['B']['vs_A1'], 2)} | {fmt(rows['A2']['vs_A1'], 2)} | {run['seconds']:.0f} |"
        )
    return "\n".join(lines)


def detection_markdown(runs: list[dict]) -> str:
    """SAIL-ON style rows for the runs whose learner reports novelty."""
    lines = [
        "| learner | condition | switch | detected | median delay steps | median delay epochs | "
        "false alarms before | dismissed before | reload / remap / new / noise |",
        "| --- | --- | --- | --- | ---: | ---: | --- | --- | --- |",
    ]
    for run in runs:
        for d in sailon.detection(run) or []:
            lines.append(
                f"| {run['learner']} | {run['condition']} | {d['switch']} | {d['detected']}/{d['trials']} | "
                f"{fmt(d['median_delay_steps'], 1)} | {fmt(d['median_delay_epochs'], 1)} | "
                f"{d['false_alarm_before']}/{d['checked_before']} | {d['dismissed_before']}/{d['checked_before']} | "
                + " / ".join(str(d["decisions"][k]) for k in sailon.DECISIONS)
                + " |"
            )
    return "\n".join(lines) if len(lines) > 2 else ""


def stored_others(kb: KnowledgeBase, runs: list[dict]) -> list[dict]:
    """The latest stored protocol run (the seed's inversion, no added noise, as many trials) of
    each (learner, condition, B length) this batch did not make."""
    key = lambda r: (r["learner"], r["condition"], r["config"]["b_epochs"])  # noqa: E731
    mine, latest = {key(r) for r in runs}, {}
    with kb.begin() as conn:
        for head in list_runs(conn):
            run = load_run(conn, head["id"])
            protocol = run["config"].get("change", "invert") == "invert" and not run["config"].get("noise")
            if protocol and key(run) not in mine and run["trials"] == runs[0]["trials"]:
                latest[key(run)] = run
    return list(latest.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="protocol.db")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-epochs", type=int, default=1000)
    ap.add_argument(
        "--learners",
        default=None,
        help="default: q,pg,ddqn,ac,ppo,capa, and ona when its binary is configured (--ona-bin or CAPA_ONA_BIN)",
    )
    ap.add_argument("--with-stored", action="store_true", help="also show the other learners stored in --db")
    ap.add_argument("--conditions", default=",".join(aba.CONDITIONS))
    ap.add_argument("--sweep", default="ac", help="learners that also get B = 500, 750, 1000 under fixedepoch")
    ap.add_argument("--ona-bin", default="")
    ap.add_argument("--ona-trials", type=int, default=10, help="ONA's trials (10: docs/reproduction.md's ONA rows)")
    ap.add_argument(
        "--with-ona",
        action="store_true",
        help="add ona to --learners (its binary: --ona-bin or CAPA_ONA_BIN); its wall time is printed with the rest",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("aba-protocol"))
    ap.add_argument("--executor", default="local", choices=["local", "ray"])
    ap.add_argument("--ray-address", default=None)
    ap.add_argument("--part-trials", type=int, default=0, help="ray: trials per part (0: whole runs)")
    ap.add_argument("--speedup", action="store_true", help="ray: time 1 against 2 local workers first")
    args = ap.parse_args()
    args.ona_bin = args.ona_bin or os.environ.get("CAPA_ONA_BIN", "")
    if args.with_ona and not args.ona_bin:
        raise SystemExit("--with-ona: ONA is not configured (--ona-bin PATH/NAR or CAPA_ONA_BIN)")
    args.learners = args.learners or "q,pg,ddqn,ac,ppo,capa" + (",ona" if args.ona_bin else "")
    if args.with_ona and "ona" not in args.learners.split(","):
        args.learners += ",ona"
    if args.speedup:
        speedup()

    jobs = []
    for learner in args.learners.split(","):
        overrides = {"binary": args.ona_bin} if learner == "ona" else {}
        trials = args.ona_trials if learner == "ona" else args.trials
        for condition in args.conditions.split(","):
            b_lengths = (
                [250, 500, 750, 1000] if condition == "fixedepoch" and learner in args.sweep.split(",") else [250]
            )
            for b in b_lengths:
                config = aba.ABAConfig(
                    condition=condition, trials=trials, seed=args.seed, max_epochs=args.max_epochs, b_epochs=b
                )
                jobs.append((learner, overrides, config))
    jobs.sort(key=lambda job: -COST.get(job[0], 1) * (job[2].b_epochs if job[2].condition == "fixedepoch" else 600))

    kb = KnowledgeBase(db_url(args.db))
    start = time.perf_counter()
    print(f"{len(jobs)} runs on {args.workers} workers into {args.db}", flush=True)

    def finished(run: dict) -> None:
        print(
            f"  run {run['id']:3d} {run['learner']:5s} {run['condition']:10s} {run['seconds']:7.0f} s  "
            f"{run['steps']:>12,} steps  ({time.perf_counter() - start:.0f} s so far)",
            flush=True,
        )

    if args.executor == "ray":
        from capa.rl.aba.executors import RayExecutor

        executor = RayExecutor(args.ray_address, args.workers)
        runs = sweeps.run_all(
            kb, [sweeps.Sweep(n, o, c, args.part_trials) for n, o, c in jobs], executor, finished=finished
        )
    else:
        runs = run_parallel(kb, jobs, args.workers, finished=finished)
    wall = time.perf_counter() - start
    print(
        f"\nwall time {wall / 60:.1f} min for {len(runs)} runs ({sum(r['seconds'] for r in runs) / 60:.1f} "
        f"min of run time), {args.workers} workers, executor {args.executor}"
    )
    print_floor(
        floor(runs, args.workers), sum(r["seconds"] for r in runs), args.workers, wall
    )  # benchmarks/aba_floor.py
    ona = [r for r in runs if r["learner"] == "ona"]
    if ona:  # its reasoners are separate processes: a run's seconds are its wall time
        print(
            "ONA: "
            + ", ".join(
                f"{r['condition']} {r['trials']} trials {r['seconds'] / 60:.1f} min "
                f"({r['steps'] / r['seconds']:.0f} steps/s)"
                for r in ona
            )
        )
    print()
    if args.with_stored:
        runs = runs + stored_others(kb, runs)
    print(markdown(runs))
    print()
    print(detection_markdown(runs))

    args.out.mkdir(parents=True, exist_ok=True)
    for condition in args.conditions.split(","):
        same = sorted(
            (
                r
                for r in runs
                if r["condition"] == condition and (condition != "fixedepoch" or r["config"]["b_epochs"] == 250)
            ),
            key=lambda r: ORDER.index(r["learner"]) if r["learner"] in ORDER else len(ORDER),
        )
        if same:
            print("wrote", report.plot_many(same, args.out / f"fig2-{condition}.png"))
    for learner in args.sweep.split(","):
        sweep = [r for r in runs if r["learner"] == learner and r["condition"] == "fixedepoch"]
        if len(sweep) > 1:
            sweep.sort(key=lambda r: r["config"]["b_epochs"])
            print("wrote", report.plot_many(sweep, args.out / f"fig6-{learner}-fixedepoch.png"))
    (args.out / "summary.md").write_text(markdown(runs) + "\n\n" + detection_markdown(runs) + "\n")
    (args.out / "summary.json").write_text(
        json.dumps(
            {
                "wall_seconds": wall,
                "workers": args.workers,
                "runs": [
                    {
                        "id": r["id"],
                        "learner": r["learner"],
                        "condition": r["condition"],
                        "b_epochs": r["config"]["b_epochs"],
                        "seconds": r["seconds"],
                        "steps": r["steps"],
                        "phases": report.summary(r),
                        "detection": sailon.detection(r),
                    }
                    for r in runs
                ],
            },
            indent=1,
        )
    )


def speedup(parts: int = 4) -> None:
    """The same `parts` parts of one DDQN run (simple, 20 trials, 5 a part) on a local Ray
    cluster of 1 worker, then of 2: the wall times and their ratio."""
    import ray

    from capa.rl.aba.executors import RayExecutor
    from capa.rl.aba.parts import Part

    config = aba.ABAConfig(condition="simple", trials=5 * parts, max_epochs=300, success_window=100)
    work = [Part("ddqn", {}, config, first, 5) for first in range(0, config.trials, 5)]
    seconds = {}
    for workers in (1, 2):
        ray.shutdown()
        executor = RayExecutor(None, workers)
        list(executor.run_parts(work[:1], lambda done, total: None))  # workers started, numba compiled
        began = time.perf_counter()
        list(executor.run_parts(work, lambda done, total: None))
        seconds[workers] = time.perf_counter() - began
        print(f"speed-up: {parts} parts of ddqn on {workers} local Ray worker(s): {seconds[workers]:.1f} s", flush=True)
    ray.shutdown()
    print(f"speed-up of 2 local Ray workers over 1: {seconds[1] / seconds[2]:.2f}x (goal >= 1.8x)\n", flush=True)


if __name__ == "__main__":
    main()
