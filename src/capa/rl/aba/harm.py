"""What a detection did: the response's effect, beside SAIL-ON's detection figures.

SAIL-ON counts a change detected when the learner said so; a response that made the trial do
worse still counts. Here each detected change is judged by what followed it, against DDQN on
the same trial (the same seed: the same environment, the same start states): the epochs the
capa trial took to meet the success rule in the phase the change began, against DDQN's in that
phase (a trial that never met the rule counts as the cap plus one). A detection after which the
trial did worse than DDQN's is a harmful response; in the summary it is no success.
"""

from __future__ import annotations

import numpy as np

from capa.rl.aba.report import phase_cap
from capa.rl.aba.sailon import trial_detection

JUDGED = ("B", "A2")  # the phases a change begins


def epochs_to_rule(run: dict, t: int, phase: str) -> int | None:
    """Epochs trial t took to meet the rule in `phase` (the cap + 1 if it never did; None if
    the phase never began)."""
    if run["start_step"][phase][t] is None:
        return None
    n = run["success"][phase][t]
    return int(n) if n is not None else int(phase_cap(run, phase)) + 1


def trial_harm(capa: dict, ddqn: dict, t: int, phase: str) -> dict | None:
    """Trial t's response to the change that begins `phase`: detected, epochs against DDQN's,
    harmful (detected, and worse than DDQN). None if the capa trial never reached the phase."""
    found = trial_detection(capa, t, phase)
    mine, theirs = epochs_to_rule(capa, t, phase), epochs_to_rule(ddqn, t, phase)
    if found is None or mine is None:
        return None
    detected = found["step"] is not None
    worse = theirs is not None and mine > theirs
    return {"detected": detected, "epochs": mine, "ddqn_epochs": theirs, "harmful": detected and worse}


def harm(capa: dict, ddqn: dict) -> dict:
    """Per run pair: detections, harmful ones, helpful ones (detected and not worse), and the
    median epochs to the rule after a detection, capa's minus DDQN's (negative: faster)."""
    rows = [r for phase in JUDGED for t in range(capa["trials"]) if (r := trial_harm(capa, ddqn, t, phase)) is not None]
    found = [r for r in rows if r["detected"]]
    gains = [r["epochs"] - r["ddqn_epochs"] for r in found if r["ddqn_epochs"] is not None]
    return {
        "responses": len(rows),
        "detected": len(found),
        "harmful": sum(r["harmful"] for r in found),
        "helpful": sum(not r["harmful"] for r in found),
        "median_epochs_vs_ddqn": float(np.median(gains)) if gains else None,
    }
