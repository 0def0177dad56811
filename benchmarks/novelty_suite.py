"""The novelty suite (issue 17): every change in B x {capa, ddqn}, the seed's simple condition,
the same seeds for both learners, and the goal table.

For each change: trials that met the success rule in B and A2, and the median epochs beyond
the success window (epochs to success minus the window: the epochs it took before the window
that met the rule began) in A1, B and A2; for capa, the share of trials whose change was
detected, the median detection delay in epochs, and novelty declared where none should be (in
A1, and in B for the harmless changes).

Goals (10 trials): capa never worse than DDQN (fewer trials meeting the rule in B or A2, or a
larger median beyond-window B); B within 0.3x A1's beyond-window epochs on every relabelling
change and on half of the dynamics changes; no novelty declared in A1 or on a harmless change;
median detection delay <= 1 epoch where a change is detected.

    python benchmarks/novelty_suite.py [--db suite.db] [--trials 10] [--workers 2] [--changes "swap=0,2;flip=3"]
    python benchmarks/novelty_suite.py --db suite.db --stored --out docs/aba   # table and plots of stored runs
    python benchmarks/novelty_suite.py --draw 20 --draw-seed 7 --trials 10 --max-epochs 400
    python benchmarks/novelty_suite.py --draw 20 --draw-seed 7 --trials 10 --max-epochs 400 --stored  # its table again

`--draw N --draw-seed S` runs N cases drawn from the classes of change (`capa.rl.aba.draws`: ranges
stated there) instead, and prints per case both learners, capa's detection and the response's
effect (`capa.rl.aba.harm`), then the goal lines: capa not worse than DDQN in B and A2 on all but
one case; B <= 0.3x A1 on every relabelling case; a change declared within 5 epochs of its onset
(a ramp's: its passing 1.5x its start) on >= 90 % of the trials; no novelty declared in A1; no
harmful response.

Runs are stored in --db; `capa --db DB abatest report RUN` reads any of them back. `--out`
writes a summary chart (suite.png: B per change, both learners) and each change's learning
curves (suite-CHANGE.png).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from capa.core.config import db_url
from capa.kb.aba_store import list_runs, load_run
from capa.kb.base import KnowledgeBase
from capa.rl.aba import draws, harm, report, sailon
from capa.rl.aba import experiment as aba
from capa.rl.aba.runs import run_parallel

SUITE = {
    "relabelling (actions)": ["invert"],
    "relabelling (sensors)": ["swap=0,2", "flip=3", "scale=1:2", "offset=0.05"],
    "dynamics": ["force_left=0.3", "force_right=0", "delay=1", "masspole=5", "friction=0.3", "drift=2"],
    "harmless": ["push=0.95", "offset=0.005"],
}
LEARNERS = ("capa", "ddqn")
RATIO_GOAL = 0.3


def kind_of(change: str) -> str:
    return next(kind for kind, changes in SUITE.items() if change in changes)


def beyond(run: dict, phase: str) -> float | None:
    """Median epochs beyond the success window; None when fewer than half the trials met the rule."""
    window = run["config"]["success_window"]
    row = next(r for r in report.summary(run) if r["phase"] == phase)
    return None if row["median"] is None else max(0.0, row["median"] - window)


def reached(run: dict, phase: str) -> int:
    return next(r for r in report.summary(run) if r["phase"] == phase)["reached"]


def detection(run: dict) -> dict:
    rows = sailon.detection(run) or []
    b = next((r for r in rows if r["switch"] == "A1->B"), None)
    if b is None:
        return {}
    return {
        "detected": f"{b['detected']}/{b['trials']}",
        "delay": b["median_delay_epochs"],
        "declared_a1": b["false_alarm_before"],
        "decisions": b["decisions"],
        "detected_n": b["detected"],
    }


def fmt(value, digits=0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def versus(capa: dict, ddqn: dict) -> tuple[float | None, float | None, float | None, float | None, bool]:
    """capa's and DDQN's B beyond the window, capa's A1, capa's B/A1, and whether capa was not
    worse (as many trials meeting the rule in B and A2, B no later)."""
    c_b, d_b, c_a1 = beyond(capa, "B"), beyond(ddqn, "B"), beyond(capa, "A1")
    ratio = None if c_b is None or not c_a1 else c_b / c_a1
    not_worse = (
        reached(capa, "B") >= reached(ddqn, "B")
        and reached(capa, "A2") >= reached(ddqn, "A2")
        and (d_b is None or (c_b is not None and c_b <= d_b))
    )
    return c_b, d_b, c_a1, ratio, not_worse


def row(change: str, capa: dict, ddqn: dict) -> tuple[str, dict]:
    c_b, d_b, c_a1, ratio, not_worse = versus(capa, ddqn)
    det = detection(capa)
    kind = kind_of(change)
    checks = {
        "not_worse": not_worse,
        "ratio": ratio is not None and ratio <= RATIO_GOAL,
        "quiet_a1": det.get("declared_a1", 0) == 0,
        "harmless_quiet": kind != "harmless" or det.get("detected_n", 0) == 0,
        "delay": det.get("delay") is None or det["delay"] <= 1,
    }
    n = capa["trials"]
    line = (
        f"| {change} | {kind} | {reached(capa, 'B')}/{n}, {fmt(c_b)} | {reached(capa, 'A2')}/{n}, "
        f"{fmt(beyond(capa, 'A2'))} | {reached(ddqn, 'B')}/{n}, {fmt(d_b)} | {reached(ddqn, 'A2')}/{n}, "
        f"{fmt(beyond(ddqn, 'A2'))} | {fmt(c_a1)} | {fmt(ratio, 2)} | {det.get('detected', '-')} | "
        f"{fmt(det.get('delay'), 1)} | {det.get('declared_a1', '-')} | "
        + " / ".join(str(det.get("decisions", {}).get(k, 0)) for k in sailon.DECISIONS)
        + f" | {'yes' if not_worse else 'NO'} |"
    )
    return line, checks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="suite.db")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-epochs", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--success-window", type=int, default=100, help="the seed's 100; smaller for a smoke run")
    ap.add_argument("--changes", default="", help="changes separated by ';' (default: the whole suite)")
    ap.add_argument("--stored", action="store_true", help="run nothing: the latest stored run of each pair in --db")
    ap.add_argument("--out", type=Path, default=None, help="write the summary chart and learning curves here")
    ap.add_argument("--draw", type=int, default=0, metavar="N", help="run N cases drawn from the change classes")
    ap.add_argument("--draw-seed", type=int, default=0, help="which draw (one you did not tune on)")
    args = ap.parse_args()
    if args.draw:
        drawn(args)
        return
    changes = args.changes.split(";") if args.changes else [c for cs in SUITE.values() for c in cs]
    for change in changes:
        kind_of(change)  # a typo stops here, not after an hour
    jobs = [
        (
            learner,
            {},
            aba.ABAConfig(
                condition="simple",
                trials=args.trials,
                seed=args.seed,
                max_epochs=args.max_epochs,
                change=change,
                success_window=args.success_window,
            ),
        )
        for change in changes
        for learner in LEARNERS
    ]
    kb = KnowledgeBase(db_url(args.db))
    if args.stored:
        runs = stored(kb)
        print(f"{len(runs)} stored runs from {args.db}")
    else:
        print(f"{len(jobs)} runs on {args.workers} workers into {args.db}", flush=True)
        runs = run_all(kb, jobs, args.workers, width=15)
    by = {(r["learner"], r["config"]["change"]): r for r in runs}
    changes = [c for c in changes if all((learner, c) in by for learner in LEARNERS)]
    trials, cap = runs[0]["trials"], runs[0]["config"]["max_epochs"]
    print(
        f"{trials} trials, simple, cap {cap} epochs per phase; cells: trials meeting the rule, median epochs "
        "beyond the window\n"
    )
    print(
        "| change | kind | capa B | capa A2 | ddqn B | ddqn A2 | capa A1 | B/A1 | detected | delay ep | "
        "declared in A1 | reload / remap / new / noise | not worse |"
    )
    print("| --- | --- | --- | --- | --- | --- | ---: | ---: | --- | ---: | ---: | --- | --- |")
    checks = {}
    for change in changes:
        line, checks[change] = row(change, by[("capa", change)], by[("ddqn", change)])
        print(line)
    relabel = [c for c in changes if kind_of(c).startswith("relabelling")]
    dynamics = [c for c in changes if kind_of(c) == "dynamics"]
    harmless = [c for c in changes if kind_of(c) == "harmless"]
    fast_dyn = sum(checks[c]["ratio"] for c in dynamics)
    goals = [
        ("capa never worse than ddqn", sum(ch["not_worse"] for ch in checks.values()), len(checks), len(checks)),
        ("B <= 0.3x A1, relabelling", sum(checks[c]["ratio"] for c in relabel), len(relabel), len(relabel)),
        ("B <= 0.3x A1, dynamics", fast_dyn, len(dynamics), int(np.ceil(len(dynamics) / 2))),
        ("no novelty declared in A1", sum(ch["quiet_a1"] for ch in checks.values()), len(checks), len(checks)),
        (
            "no novelty declared, harmless",
            sum(checks[c]["harmless_quiet"] for c in harmless),
            len(harmless),
            len(harmless),
        ),
        ("median delay <= 1 epoch", sum(ch["delay"] for ch in checks.values()), len(checks), len(checks)),
    ]
    print("\n| goal | met on | needed | verdict |\n| --- | ---: | ---: | --- |")
    for name, met, total, needed in goals:
        print(f"| {name} | {met}/{total} | {needed} | {'met' if met >= needed else 'missed'} |")
    if args.out is not None:
        print("wrote", chart(by, changes, args.out / "suite.png"))
        for change in changes:
            name = change.replace("=", "-").replace(",", "-").replace(":", "-")
            report.plot_many([by[(learner, change)] for learner in LEARNERS], args.out / f"suite-{name}.png")


def stored(kb: KnowledgeBase) -> list[dict]:
    """The latest finished run of each (learner, change) of the suite's learners."""
    latest: dict[tuple[str, str], dict] = {}
    with kb.begin() as conn:
        for head in list_runs(conn):
            if head["learner"] in LEARNERS and head["condition"] == "simple" and head["status"] == "done":
                run = load_run(conn, head["id"])
                if run is not None:
                    latest[(run["learner"], run["config"]["change"])] = run
    return list(latest.values())


def run_all(kb: KnowledgeBase, jobs: list, workers: int, width: int) -> list[dict]:
    """`run_parallel` with a line per finished run (its change padded to `width`), then the wall time."""
    start = time.perf_counter()
    runs = run_parallel(
        kb,
        jobs,
        workers,
        finished=lambda run: print(
            f"  run {run['id']:3d} {run['learner']:5s} {run['config']['change']:{width}s} {run['seconds']:6.0f} s "
            f"({time.perf_counter() - start:.0f} s so far)",
            flush=True,
        ),
    )
    print(f"\nwall time {(time.perf_counter() - start) / 60:.1f} min")
    return runs


_SAME_RUN = ("condition", "trials", "seed", "max_epochs", "change", "change_steps", "noise", "success_window")


def stored_like(kb: KnowledgeBase, jobs: list) -> list[dict]:
    """The latest finished run of each job's learner and configuration; exits naming the first
    job with none stored (run it without --stored)."""
    latest: dict[tuple, dict] = {}
    with kb.begin() as conn:
        for head in list_runs(conn):  # oldest first: a later run of the same settings replaces it
            if head["status"] == "done" and (run := load_run(conn, head["id"])) is not None:
                latest[(run["learner"], *(run["config"].get(f) for f in _SAME_RUN))] = run
    found = []
    for learner, _, config in jobs:
        run = latest.get((learner, *(getattr(config, f) for f in _SAME_RUN)))
        if run is None:
            raise SystemExit(f"no finished {learner} run of {config.change!r} like this draw's in the database")
        found.append(run)
    return found


def chart(by: dict, changes: list[str], path: Path) -> Path:
    """Per change, the trials that met the rule in B and their median epochs beyond the window."""
    plt = report._pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
    x = np.arange(len(changes))
    for offset, learner in ((-0.2, "capa"), (0.2, "ddqn")):
        met = [reached(by[(learner, c)], "B") for c in changes]
        late = [beyond(by[(learner, c)], "B") for c in changes]
        top.bar(x + offset, met, width=0.4, label=learner)
        bottom.bar(x + offset, [np.nan if v is None else v for v in late], width=0.4, label=learner)
        for i, v in enumerate(late):
            if v is None or v == 0:  # "-": fewer than half met the rule; "0": met at the window
                bottom.text(x[i] + offset, 3, "-" if v is None else "0", ha="center")
    top.set_ylabel("trials meeting the rule in B")
    bottom.set_ylabel("median epochs beyond the window, B")
    bottom.set_xticks(x, changes, rotation=30, ha="right")
    top.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- the drawn suite ---------------------------------------------------------------------------


def onset_delay(run: dict, t: int, case: draws.Case) -> int | None:
    """Epochs of B from the change's onset (a ramp's: `Case.onset_steps`) to trial t's declared
    detection (0 if declared before it); None if none was declared in B."""
    found = sailon.trial_detection(run, t, "B")
    if found is None or found["step"] is None:
        return None
    late = found["delay_steps"] - case.onset_steps()
    ends = np.cumsum(run["epoch_steps"]["B"][t])
    return (
        0
        if late <= 0
        else int(
            np.searchsorted(ends, found["delay_steps"], side="left")
            - np.searchsorted(ends, case.onset_steps(), side="left")
        )
    )


def drawn(args) -> None:
    cases = draws.draw(args.draw, args.draw_seed)
    configs = {
        c: aba.ABAConfig(
            condition="simple",
            trials=args.trials,
            seed=args.seed,
            max_epochs=args.max_epochs,
            change=c.change,
            change_steps=c.change_steps,
            noise=c.noise,
            noise_phases="B" if c.noise else "A1,B,A2",
            success_window=args.success_window,
        )
        for c in cases
    }
    jobs = [(learner, {}, configs[c]) for c in cases for learner in LEARNERS]
    kb = KnowledgeBase(db_url(args.db))
    if args.stored:  # the draw's table from the runs already in --db: nothing runs again
        runs = stored_like(kb, jobs)
        print(f"draw {args.draw_seed}: {len(cases)} cases, {len(runs)} stored runs from {args.db}\n")
    else:
        print(
            f"draw {args.draw_seed}: {len(cases)} cases, {len(jobs)} runs on {args.workers} workers into {args.db}",
            flush=True,
        )
        runs = run_all(kb, jobs, args.workers, width=24)
        print()

    def key(config: dict) -> tuple:
        return config["change"], config["change_steps"], config["noise"]

    by = {(r["learner"], key(r["config"])): r for r in runs}
    print(
        f"{args.trials} trials, simple, cap {args.max_epochs}; cells: trials meeting the rule, median epochs "
        "beyond the window; detected within 5 epochs of onset; harmful / detected responses\n"
    )
    print(
        "| case | class | capa B | capa A2 | ddqn B | ddqn A2 | B/A1 | declared <= 5 ep | A1 declared | "
        "harmful / detected | not worse |"
    )
    print("| --- | --- | --- | --- | --- | --- | ---: | --- | ---: | --- | --- |")
    totals = {"not_worse": 0, "relabel": 0, "relabel_ok": 0, "timely": 0, "changes": 0, "a1": 0, "harmful": 0}
    for case in cases:
        k = key(asdict(configs[case]))
        capa, ddqn = by[("capa", k)], by[("ddqn", k)]
        c_b, d_b, _, ratio, not_worse = versus(capa, ddqn)
        det = detection(capa)
        effect = harm.harm(capa, ddqn)
        delays = [onset_delay(capa, t, case) for t in range(capa["trials"]) if capa["start_step"]["B"][t] is not None]
        timely = sum(d is not None and d <= 5 for d in delays)
        totals["not_worse"] += not_worse
        totals["a1"] += det.get("declared_a1", 0)
        totals["harmful"] += effect["harmful"]
        if case.klass != "harmless":
            totals["timely"] += timely
            totals["changes"] += len(delays)
        if case.klass == "relabelling":
            totals["relabel"] += 1
            totals["relabel_ok"] += ratio is not None and ratio <= RATIO_GOAL
        n = capa["trials"]
        print(
            f"| {case.label} | {case.klass} | {reached(capa, 'B')}/{n}, {fmt(c_b)} | {reached(capa, 'A2')}/{n}, "
            f"{fmt(beyond(capa, 'A2'))} | {reached(ddqn, 'B')}/{n}, {fmt(d_b)} | {reached(ddqn, 'A2')}/{n}, "
            f"{fmt(beyond(ddqn, 'A2'))} | {fmt(ratio, 2)} | {timely}/{len(delays)} | {det.get('declared_a1', '-')} | "
            f"{effect['harmful']} / {effect['detected']} | {'yes' if not_worse else 'NO'} |"
        )
    share = totals["timely"] / totals["changes"] if totals["changes"] else 0.0
    goals = [
        (
            "capa not worse than ddqn in B and A2",
            f"{totals['not_worse']}/{len(cases)}",
            f">= {len(cases) - 1}",
            totals["not_worse"] >= len(cases) - 1,
        ),
        (
            "B <= 0.3x A1, every relabelling case",
            f"{totals['relabel_ok']}/{totals['relabel']}",
            "all",
            totals["relabel_ok"] == totals["relabel"],
        ),
        (
            "declared within 5 epochs of onset",
            f"{totals['timely']}/{totals['changes']} ({share:.0%})",
            ">= 90 %",
            share >= 0.9,
        ),
        ("novelty declared in A1", str(totals["a1"]), "0", totals["a1"] == 0),
        ("harmful responses", str(totals["harmful"]), "0", totals["harmful"] == 0),
    ]
    print("\n| goal | measured | needed | verdict |\n| --- | ---: | ---: | --- |")
    for name, measured, needed, ok in goals:
        print(f"| {name} | {measured} | {needed} | {'met' if ok else 'missed'} |")


if __name__ == "__main__":
    main()
