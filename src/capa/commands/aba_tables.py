"""The tables, JSON and files `capa abatest` prints for its runs (run, list, report)."""

from __future__ import annotations

from datetime import UTC
from pathlib import Path

from capa.commands.common import err, fmt, out, print_json, table


def run_json(run: dict, out_dir: Path | None) -> dict:
    from capa.rl.aba import report, sailon

    return {
        "run": run["id"],
        "status": run["status"],
        "learner": run["learner"],
        "condition": run["condition"],
        "trials": run["trials"],
        "seconds": run["seconds"],
        "steps": run["steps"],
        "change": run["config"].get("change", "invert"),
        "noise": run["config"].get("noise", 0.0),
        "phases": report.summary(run),
        "detection": sailon.detection(run),
        "files": written_files(run, out_dir),
    }


def written_files(run: dict, out_dir: Path | None) -> list[str]:
    from capa.rl.aba import report

    if out_dir is None:
        return []
    stem = f"run{run['id']}-{run['learner']}-{run['condition']}"
    return [str(report.plot(run, out_dir / f"{stem}.png")), str(report.write_csv(run, out_dir / f"{stem}.csv"))]


def print_runs(runs: list[dict], as_json: bool, out_dir: Path | None) -> None:
    """One JSON object for one run, a list for several; else a table each."""
    if as_json:
        data = [run_json(r, out_dir) for r in runs]
        print_json(data[0] if len(data) == 1 else data)
        return
    for run in runs:
        print_run(run, out_dir)


def iqr(row: dict) -> str:
    from capa.rl.aba import report

    if row["q1"] is None:
        return f">{row['cap']}"
    return f"{report.epochs_text(row['q1'], row['cap'])} to {report.epochs_text(row['q3'], row['cap'])}"


def print_run(run: dict, out_dir: Path | None) -> None:
    from capa.rl.aba import report, sailon

    rows = report.summary(run)
    files = written_files(run, out_dir)
    config = run["config"]
    setting = "".join(
        [
            f", B: {config['change']}" if config.get("change", "invert") != "invert" else "",
            f", noise {config['noise']:g}" if config.get("noise") else "",
            f" in {config['noise_phases']}"
            if config.get("noise") and config.get("noise_phases", "A1,B,A2") != "A1,B,A2"
            else "",
        ]
    )
    partial = (
        ""
        if run["status"] == "done"
        else (f" - PARTIAL ({run['status']}; continue with: capa abatest resume {run['id']})")
    )
    out.print(
        table(
            f"run {run['id']}: {run['learner']}, {run['condition']}{setting}, {run['trials']} trials, "
            f"{run['seconds']:.1f} s, {run['steps']:,} steps{partial}",
            ["phase", "reached", "median epochs to success", "IQR", "beyond window", "vs A1"],
            [
                [
                    r["phase"],
                    f"{r['reached']}/{r['trials']}",
                    report.epochs_text(r["median"], r["cap"]),
                    iqr(r),
                    report.epochs_text(r["beyond_window"], r["cap"] - config.get("success_window", 100)),
                    fmt(r["vs_A1"], 2),
                ]
                for r in rows
            ],
            justify_right={"median epochs to success", "beyond window", "vs A1"},
        )
    )
    detection = sailon.detection(run)
    if detection:
        out.print(
            table(
                "novelty detection: medians of the delay from the switch to the alarm the learner confirmed; "
                "novelty declared (false alarms) and alarms dismissed in the phase before",
                [
                    "switch",
                    "detected",
                    "delay steps",
                    "delay epochs",
                    "false alarms",
                    "dismissed",
                    "reload/remap/new/noise",
                ],
                [
                    [
                        d["switch"],
                        f"{d['detected']}/{d['trials']}",
                        fmt(d["median_delay_steps"], 1),
                        fmt(d["median_delay_epochs"], 1),
                        f"{d['false_alarm_before']}/{d['checked_before']}",
                        f"{d['dismissed_before']}/{d['checked_before']}",
                        "/".join(str(d["decisions"][k]) for k in sailon.DECISIONS),
                    ]
                    for d in detection
                ],
                justify_right={"delay steps", "delay epochs"},
            )
        )
    for f in files:
        err.print(f"wrote {f}")


def status(run: dict) -> str:
    """`running` says how old its heartbeat is: a stale one means its process is gone (killed)."""
    if run["status"] != "running" or run["updated_at"] is None:
        return run["status"]

    from capa.kb.models import utcnow

    beat = run["updated_at"] if run["updated_at"].tzinfo else run["updated_at"].replace(tzinfo=UTC)
    age = (utcnow() - beat).total_seconds()
    return f"running (heartbeat {age / 60:.0f} min ago)" if age >= 60 else "running"
