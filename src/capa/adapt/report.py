"""The seed's two figures for an adapt run, from its stored steps, and its learning curve.

- novelty-detection accuracy: the share of labelled observations whose decision (known,
  similar, unfamiliar) matched the stream's ground truth (seed 000 reports 89 %), and the
  same against the AKB as it has grown during the run;
- adaptation accuracy: the share whose chosen response set was appropriate (80 %).
Plus decisions and actions taken, tasks learned, the per-task confusion (truth label -> the
set chosen) and both accuracies as a running mean over the stream.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from capa.adapt.steps import detected
from capa.core.files import atomic_path, output_dir

SEED_DETECTION, SEED_ADAPTATION = 0.89, 0.80
CURVE_WINDOW = 50


def _against_growing_akb(step: dict) -> bool | None:
    return None if step["truth"] is None else detected(step["truth"], step["decision"])


def tasks_made(steps: list[dict], candidates: dict[int, str]) -> dict[str, dict]:
    """Per task the run made: the observations that went into it (its candidates, and those
    counted into it later) and its purity, the share of them from its most common true label."""
    made = {s["new_task"] for s in steps if s["new_task"]}
    members: dict[str, dict[int, str | None]] = {name: {} for name in made}
    for s in steps:
        if s["counted_task"] in members:
            members[s["counted_task"]][s["seq"]] = s["label"]
    by_seq = {s["seq"]: s["label"] for s in steps}
    for seq, name in candidates.items():
        if name in members:
            members[name][seq] = by_seq.get(seq)
    out = {}
    for name in sorted(made):
        labels = Counter(v for v in members[name].values() if v is not None)
        main, n = labels.most_common(1)[0] if labels else (None, 0)
        out[name] = {
            "observations": len(members[name]),
            "main": main,
            "purity": n / sum(labels.values()) if labels else None,
        }
    return out


def evaluate(run: dict, steps: list[dict], candidates: dict[int, str] | None = None) -> dict:
    det = [s["detection_correct"] for s in steps if s["detection_correct"] is not None]
    grown = [g for g in map(_against_growing_akb, steps) if g is not None]
    ada = [s["adaptation_correct"] for s in steps if s["adaptation_correct"] is not None]
    confusion: dict[str, Counter] = defaultdict(Counter)
    for s in steps:
        if s["label"] is not None:
            confusion[s["label"]][s["chosen_set"]] += 1
    by_truth: dict[str, list[bool]] = defaultdict(list)
    for s in steps:
        if s["adaptation_correct"] is not None:
            by_truth[s["truth"]].append(bool(s["adaptation_correct"]))
    return {
        "run": run["id"],
        "source": run["source"],
        "status": run["status"],
        "observations": len(steps),
        "labelled": len(ada),
        "novelty_detection_accuracy": float(np.mean(det)) if det else None,
        # The same decisions judged against the AKB as it has grown: a novel task learned on
        # the way and then recognised as known counts as right here, wrong above.
        "novelty_detection_accuracy_growing_akb": float(np.mean(grown)) if grown else None,
        "adaptation_accuracy": float(np.mean(ada)) if ada else None,
        "seed": {"novelty_detection_accuracy": SEED_DETECTION, "adaptation_accuracy": SEED_ADAPTATION},
        "adaptation_by_truth": {k: float(np.mean(v)) for k, v in sorted(by_truth.items())},
        "decisions": dict(Counter(s["decision"] for s in steps)),
        "detection_confusion": {
            f"{t}->{d}": n
            for (t, d), n in sorted(
                Counter((s["kind"] or s["truth"], s["decision"]) for s in steps if (s["kind"] or s["truth"])).items()
            )
        },
        "actions": dict(Counter(s["action"] for s in steps)),
        # Tasks the run made and kept (a transfer that feedback showed to be a known task was
        # merged back into it and is not among them).
        "tasks_learned": sorted({s["new_task"] for s in steps if s["new_task"]}),
        "tasks_made": tasks_made(steps, candidates or {}),
        # The stream's novel tasks: labels of lines whose kind says new to the isolated-learning AKB.
        "novel_tasks": len({s["label"] for s in steps if s["label"] and s["kind"] in ("similar", "unfamiliar")}),
        "confusion": {label: dict(c.most_common()) for label, c in sorted(confusion.items())},
    }


def running(values: list[bool | None], window: int = CURVE_WINDOW) -> np.ndarray:
    a = np.array([np.nan if v is None else float(v) for v in values])
    out = np.full(len(a), np.nan)
    for i in range(len(a)):
        part = a[max(0, i - window + 1) : i + 1]
        part = part[~np.isnan(part)]
        if len(part):
            out[i] = part.mean()
    return out


def plot(run: dict, steps: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for values, label, colour, seed in (
        ([s["detection_correct"] for s in steps], "novelty detection (the stream's kinds)", "tab:blue", SEED_DETECTION),
        ([_against_growing_akb(s) for s in steps], "novelty detection (the grown AKB)", "tab:purple", None),
        ([s["adaptation_correct"] for s in steps], "adaptation", "tab:green", SEED_ADAPTATION),
    ):
        ax.plot(running(values), color=colour, label=f"{label}, {CURVE_WINDOW}-observation mean")
        if seed is not None:
            ax.axhline(seed, color=colour, linestyle=":", linewidth=1)
    ax.set(
        xlabel="observation",
        ylabel="accuracy",
        ylim=(0, 1.02),
        title=f"adapt run {run['id']}: accuracy over the stream (dotted: seed 000's 89 % and 80 %)",
    )
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    output_dir(path.parent)
    with atomic_path(path) as partial:
        fig.savefig(partial, dpi=110)
    plt.close(fig)
    return path
