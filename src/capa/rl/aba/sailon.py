"""Novelty metrics of a stored ABA run, in the style of DARPA SAIL-ON's evaluations.

For each switch (A1 -> B, B -> A2) and each trial that reached the new phase:
- detected: the learner raised an alarm in the new phase and its decision after the probe
  was not "false alarm" (an alarm it dismissed itself is not a detection);
- detection delay: from the switch to that alarm, in steps (the new phase's first step is 1)
  and in epochs (0: within the new phase's first epoch);
- false alarm before the switch: novelty declared (an alarm confirmed by a reload, remap or
  new context) in the phase before it, after that phase's own change was detected (A1 has no
  change, so any declaration there counts); alarms the learner dismissed after its probe
  are counted apart, as "dismissed" (they cost a probe, not a change of behaviour).
These apply to learners that report events (`reports_events`); for every learner the report
also gives epochs to success beyond the success window (`report.summary`).
"""

from __future__ import annotations

import numpy as np

from capa.rl.aba.report import epoch_in, phase_bounds

SWITCHES = (("A1", "B"), ("B", "A2"))
DECISIONS = ("reload", "remap", "new", "noise")  # what a confirmed alarm leads to
UNDECIDED = ("alarm", "plan")  # events that decide nothing: an alarm, the planner's start or drop


def _alarms(events: list[dict], lo: int, hi: int) -> list[tuple[dict, str | None]]:
    """Alarms with lo < step <= hi, each with the decision that followed it (None: none yet)."""
    found = []
    for i, event in enumerate(events):
        if event["event"] == "alarm" and lo < event["step"] <= hi:
            decision = next((e["event"] for e in events[i + 1 :] if e["event"] not in UNDECIDED), None)
            found.append((event, decision))
    return found


def trial_detection(run: dict, t: int, phase: str) -> dict | None:
    """The detection of the change that starts `phase` in trial t; None if the phase never began."""
    bounds = phase_bounds(run, t, phase)
    if bounds is None:
        return None
    start, end = bounds
    for alarm, decision in _alarms(run["events"][t], start, end):
        if decision in DECISIONS:
            delay = alarm["step"] - start
            return {
                "delay_steps": delay,
                "delay_epochs": epoch_in(run, t, phase, delay),
                "decision": decision,
                "step": alarm["step"],
            }
    return {"delay_steps": None, "delay_epochs": None, "decision": None, "step": None}


def alarms_before(run: dict, t: int, before: str) -> tuple[bool, bool] | None:
    """(novelty declared, an alarm dismissed) in `before` after its own change was detected."""
    bounds = phase_bounds(run, t, before)
    if bounds is None:
        return None
    start, end = bounds
    if before != "A1":
        own = trial_detection(run, t, before)
        if own is None or own["step"] is None:
            return None  # the phase's own change was never detected: its alarms are not "false"
        start = own["step"]
    decisions = [d for a, d in _alarms(run["events"][t], start, end) if a["step"] > start]
    return any(d in DECISIONS for d in decisions), any(d not in DECISIONS for d in decisions)


def detection(run: dict) -> list[dict] | None:
    """Per switch: trials that reached the new phase, detected, false alarms before, median and
    quartiles of the delays over the detected trials, and how the detections were resolved."""
    if not run.get("reports_events"):
        return None
    rows = []
    for before, after in SWITCHES:
        per_trial = [trial_detection(run, t, after) for t in range(run["trials"])]
        reached = [d for d in per_trial if d is not None]
        found = [d for d in reached if d["delay_steps"] is not None]
        checked = [f for f in (alarms_before(run, t, before) for t in range(run["trials"])) if f is not None]
        steps = np.array([d["delay_steps"] for d in found], dtype=float)
        epochs = np.array([d["delay_epochs"] for d in found], dtype=float)
        rows.append(
            {
                "switch": f"{before}->{after}",
                "trials": len(reached),
                "detected": len(found),
                "false_alarm_before": sum(declared for declared, _ in checked),
                "dismissed_before": sum(dismissed for _, dismissed in checked),
                "checked_before": len(checked),
                "median_delay_steps": float(np.median(steps)) if len(found) else None,
                "median_delay_epochs": float(np.median(epochs)) if len(found) else None,
                "q3_delay_epochs": float(np.percentile(epochs, 75)) if len(found) else None,
                "decisions": {k: sum(d["decision"] == k for d in found) for k in DECISIONS},
            }
        )
    return rows
