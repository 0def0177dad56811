"""Tables and plots of stored ABA runs: the seed's Fig. 2 and its numbers."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from capa.core.files import atomic_path, output_dir, replace_atomically

if TYPE_CHECKING:
    from matplotlib.axes import Axes

PHASES = ("A1", "B", "A2")
COLOURS = {"A1": "tab:blue", "B": "tab:red", "A2": "tab:green"}
ROLLING = 5  # epochs: the seed's rolling-mean window


def phase_cap(run: dict, phase: str) -> int:
    """The most epochs a trial could spend in `phase`."""
    config = run["config"]
    if run["condition"] == "fixedepoch":
        return config["b_epochs"] if phase == "B" else config["a_epochs"]
    return config["max_epochs"]


def epochs_text(value: float | None, cap: int, digits: int = 1) -> str:
    """A median or quartile of epochs-to-success; None means later than the phase's cap."""
    return f">{cap}" if value is None else f"{value:.{digits}f}"


def censored_percentile(values: np.ndarray, q: float) -> float | None:
    """numpy's linear percentile where inf stands for "later than the cap": None when the
    percentile falls on or next to such a value."""
    if not len(values):
        return None
    a = np.sort(values)
    pos = q / 100 * (len(a) - 1)
    lo, hi = int(np.floor(pos)), int(np.ceil(pos))
    if np.isinf(a[hi]) and (hi != lo or np.isinf(a[lo])):
        return None
    return float(a[lo] + (pos - lo) * (a[hi] - a[lo])) if hi != lo else float(a[lo])


def summary(run: dict) -> list[dict]:
    """Per phase: success rate, median and IQR of epochs-to-success, ratios to A1.

    A trial that never met the rule in a phase took more than the phase's epochs: it counts
    as infinitely late (right-censored), not as missing. Leaving it out would flatter a
    learner whose slow trials never arrive (5 of 30 reaching quickly would look fast). So the
    median is over all trials and is None ("more than the cap") once fewer than half reached;
    the same for the quartiles. `median_reached` is the median over the trials that did.
    A trial with no epoch stored yet (a split run's part still to compute) is not counted at all:
    it has not failed, it has not run.
    """
    rows: list[dict[str, Any]] = []
    medians = {}
    stored = run.get("epoch_steps")
    ran = [t for t in range(len(run["success"]["A1"])) if stored is None or any(stored[p][t] for p in PHASES)]
    for phase in PHASES:
        values = [run["success"][phase][t] for t in ran]
        reached = np.array([n for n in values if n is not None], dtype=float)
        censored = np.array([np.inf if n is None else n for n in values], dtype=float)

        medians[phase] = censored_percentile(censored, 50)
        rows.append(
            {
                "phase": phase,
                "trials": len(values),
                "reached": int(len(reached)),
                "success_rate": len(reached) / max(1, len(values)),
                "cap": phase_cap(run, phase),
                "median": medians[phase],
                "q1": censored_percentile(censored, 25),
                "q3": censored_percentile(censored, 75),
                "median_reached": float(np.median(reached)) if len(reached) else None,
            }
        )
    window = run["config"].get("success_window", 100)
    for row in rows:
        a1, mine = medians["A1"], medians[row["phase"]]
        row["vs_A1"] = mine / a1 if a1 and mine is not None else None  # B/A1 transfer, A2/A1 forgetting
        # SAIL-ON's view: no trial can succeed before its first full window, so what a learner
        # adds is the epochs beyond it (0: every epoch of the first window already good enough).
        row["beyond_window"] = mine - window if mine is not None else None
    return rows


def rolling(steps: list[int], window: int = ROLLING) -> np.ndarray:
    a = np.asarray(steps, dtype=float)
    if len(a) < window:
        return a
    kernel = np.ones(window) / window
    return np.concatenate([a[: window - 1], np.convolve(a, kernel, mode="valid")])


def curves(run: dict) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Per phase: (median, q1, q3) over trials of the rolling mean, epoch by epoch, and the
    x offset where the phase starts (after the median length of the phases before it)."""
    out, offset = {}, 0
    for phase in PHASES:
        series = [rolling(s) for s in run["epoch_steps"][phase] if len(s)]
        if not series:
            continue
        length = int(np.median([len(s) for s in series]))
        grid = np.full((len(series), max(len(s) for s in series)), np.nan)
        for i, s in enumerate(series):
            grid[i, : len(s)] = s
        grid = grid[:, :length]
        with np.errstate(all="ignore"):
            med, q1, q3 = (np.nanpercentile(grid, q, axis=0) for q in (50, 25, 75))
        out[phase] = (med, q1, q3, offset)
        offset += length
    return out


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_curves(ax: Axes, run: dict, title: str, xmax: int | None = None) -> None:
    for phase, (med, q1, q3, offset) in curves(run).items():
        x = offset + np.arange(len(med))
        ax.plot(x, med, color=COLOURS[phase], label=phase, linewidth=1.2)
        ax.fill_between(x, q1, q3, color=COLOURS[phase], alpha=0.25, linewidth=0)
    ax.axhline(195, color="gray", linestyle=":", linewidth=1)
    ax.set(ylabel=f"steps ({ROLLING}-epoch mean)", ylim=(0, 205), title=title)
    if xmax:
        ax.set_xlim(0, xmax)
    # Above the axes: inside, some corner always hides a curve (A2's, in q runs).
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=3, fontsize=8, frameon=False)


DECISION_MARKS = {  # what a learner that reports events decided, as drawn on the curves
    "remap": ("tab:green", "v"),
    "reload": ("tab:blue", "v"),
    "new": ("tab:red", "v"),
    "noise": ("tab:purple", "v"),
    "harmless": ("tab:gray", "v"),
    "false alarm": ("lightgray", "x"),
}


def _draw_decisions(ax: Axes, run: dict) -> None:
    """Each trial's decisions after a probe, at the epoch of its phase they came in, along the
    top of the curves (one row per kind; the dashboard lists them with their explanations)."""
    found = decisions(run)
    if not found:
        return
    offsets = {phase: c[3] for phase, c in curves(run).items()}
    for row, (kind, (colour, marker)) in enumerate(DECISION_MARKS.items()):
        xs = [offsets[d["phase"]] + d["epoch"] for d in found if d["decision"] == kind and d["phase"] in offsets]
        if xs:
            ax.scatter(xs, np.full(len(xs), 200 - 4 * row), color=colour, marker=marker, s=16, label=kind, zorder=3)
    ax.legend(loc="lower left", bbox_to_anchor=(0, 1.0), ncol=9, fontsize=8, frameon=False)
    ax.set_title(ax.get_title(), pad=18)  # above the legend, which now holds the decisions too


def plot(run: dict, path: Path) -> Path:
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [3, 1]})
    _draw_curves(left, run, f"{run['learner']} - {run['condition']}: median and IQR over {run['trials']} trials")
    _draw_decisions(left, run)
    left.set_xlabel("epoch")
    top = max(phase_cap(run, p) for p in PHASES)
    for i, panel in enumerate(per_trial(run)):
        ys, met_ = panel["epochs"], panel["met"]
        x = np.full(len(ys), i) + (np.linspace(-0.15, 0.15, len(ys)) if len(ys) > 1 else 0.0)
        colour = COLOURS[panel["phase"]]
        right.scatter(x[met_], ys[met_], color=colour, s=12)
        right.scatter(x[~met_], ys[~met_], facecolors="none", edgecolors=colour, s=14, marker="^")
        right.hlines(
            panel["median_y"],
            i - 0.3,
            i + 0.3,
            color="black",
            linestyles="solid" if panel["median"] is not None else "dashed",
        )
    right.set(xticks=range(3), xticklabels=PHASES, ylabel="epochs to success", ylim=(0, top * 1.08))
    right.set_title("per trial (hollow: not met)", fontsize=9)
    fig.tight_layout()
    output_dir(path.parent)
    with atomic_path(path) as partial:
        fig.savefig(partial, dpi=110)
    plt.close(fig)
    return path


def per_trial(run: dict) -> list[dict]:
    """The per-trial panel, per phase: each trial's epochs to success, a trial that never met
    the rule drawn at the cap (hollow: later than it, not missing), and the table's censored
    median (`summary`), at the cap when more than half never met the rule."""
    out = []
    for row in summary(run):
        values = run["success"][row["phase"]]
        out.append(
            {
                "phase": row["phase"],
                "epochs": np.array([row["cap"] if n is None else n for n in values], dtype=float),
                "met": np.array([n is not None for n in values], dtype=bool),
                "median": row["median"],
                "median_y": row["cap"] if row["median"] is None else row["median"],
            }
        )
    return out


def plot_many(runs: list[dict], path: Path) -> Path:
    """Runs one above the other on one x scale: the seed's Fig. 6 (FixedEPOCH with B of 250,
    500, 750, 1000 epochs) or Fig. 2 (all learners of one condition)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(runs), 1, figsize=(10, 2.6 * len(runs)), sharex=True, squeeze=False)
    xmax = max(sum(len(c[0]) for c in curves(r).values()) for r in runs)
    for ax, run in zip(axes[:, 0], runs):
        b = run["config"].get("b_epochs") if run["condition"] == "fixedepoch" else None
        label = f"run {run['id']}: {run['learner']} - {run['condition']}" + (f", B = {b} epochs" if b else "")
        _draw_curves(ax, run, label, xmax)
    axes[-1, 0].set_xlabel("epoch")
    fig.tight_layout()
    output_dir(path.parent)
    with atomic_path(path) as partial:
        fig.savefig(partial, dpi=100)
    plt.close(fig)
    return path


def write_csv(run: dict, path: Path) -> Path:
    output_dir(path.parent)
    with replace_atomically(path) as f:
        w = csv.writer(f)
        w.writerow(["trial", "phase", "epoch", "steps"])
        for phase in PHASES:
            for trial, steps in enumerate(run["epoch_steps"][phase]):
                w.writerows((trial, phase, e, s) for e, s in enumerate(steps))
    return path


def phase_bounds(run: dict, t: int, phase: str) -> tuple[int, int] | None:
    """(steps before the phase began, steps before the next began or the trial's last step)."""
    i = PHASES.index(phase)
    start = run["start_step"][phase][t]
    if start is None:
        return None
    nxt = run["start_step"][PHASES[i + 1]][t] if i + 1 < len(PHASES) else None
    end = nxt if nxt is not None else start + sum(run["epoch_steps"][phase][t])
    return int(start), int(end)


def epoch_in(run: dict, t: int, phase: str, steps_into: int) -> int:
    """The epoch of trial t's `phase` (0: its first) in which its `steps_into`-th step fell."""
    return int(np.searchsorted(np.cumsum(run["epoch_steps"][phase][t]), steps_into, side="left"))


def _explained(event: dict) -> str:
    """What a decision said, in words: the relabelling, sensor map and delay it adopted, or why."""
    kind = event["event"]
    if kind == "false alarm":
        return "dismissed: what the agent had still explains the probe"
    if kind == "noise":
        return f"noise rose on readings {', '.join(map(str, event.get('readings', [])))}"
    if kind == "harmless":
        return "the policy kept coping: recorded harmless"
    if kind == "plan":
        acts = event.get("planner") == "acts"
        return "acting by the planner" if acts else "the planner did not cope: the policy acts"
    said = []
    perm = event.get("perm") or []
    if perm and perm != sorted(perm):
        said.append(f"actions relabelled {perm}")
    if event.get("sensors") not in (None, "identity"):
        said.append(f"sensors {event['sensors']}")
    if event.get("delay"):
        said.append(f"actions {event['delay']} steps late")
    if kind == "reload":
        said.append(f"context {event.get('context')} again")
    if kind == "new":
        said.insert(0, f"a new context, its policy from context {event.get('context')}")
        said += [
            note for key, note in (("gradual", "a slow change"), ("reopened", "harmless after all")) if event.get(key)
        ]
    return "; ".join(said)


def decisions(run: dict) -> list[dict]:
    """Every decision the learner made after a probe (alarms dismissed included), per trial,
    placed in its phase and epoch: what the dashboard lists and draws on the curves."""
    out = []
    for t, events in enumerate(run.get("events") or []):
        bounds = {phase: phase_bounds(run, t, phase) for phase in PHASES}
        for event in events:
            if event["event"] == "alarm":
                continue
            placed = next(
                ((p, b[0]) for p, b in bounds.items() if b is not None and b[0] < event["step"] <= b[1]), None
            )
            if placed is None:
                continue
            phase, start = placed
            out.append(
                {
                    "trial": t,
                    "phase": phase,
                    "epoch": epoch_in(run, t, phase, event["step"] - start),
                    "step": event["step"],
                    "decision": event["event"],
                    "explanation": _explained(event),
                }
            )
    return out
