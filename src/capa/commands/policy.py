"""`capa kb policy`: the stored task-set policy and its training curve; `tune` searches its settings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from capa.commands.common import (
    JsonFlag,
    err,
    fmt,
    out,
    print_json,
    state,
    table,
    wants_json,
)
from capa.core.errors import CapaError, InputError
from capa.core.files import atomic_path, output_dir

app = typer.Typer(rich_markup_mode="markdown", invoke_without_command=True)


@app.callback()
def policy(
    ctx: typer.Context,
    out_dir: Annotated[
        Path | None, typer.Option("--out", file_okay=False, help="Write the training curve as a PNG here.")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """The task-set policy `capa kb build` trained: settings, the tasks its actions stand for,
    and its training curve (share of right response sets per episode).

    Example: capa kb policy --out plots/
    """
    if ctx.invoked_subcommand is not None:
        return
    import numpy as np

    from capa.kb.queries import task_ids
    from capa.rl.taskset import training as taskset

    kb = state(ctx).kb()
    stored = taskset.load(kb)
    if stored is None:
        raise CapaError("no task-set policy yet; `capa kb build FILE.jsonl` trains one")
    with kb.begin() as conn:
        names = {tid: name for name, tid in task_ids(conn).items()}
    used = [(i, names.get(t, f"task #{t}")) for i, t in enumerate(stored.slots) if t is not None]
    accuracy = [c["accuracy"] for c in stored.curve]
    data = {
        "policy": stored.id,
        "kb_revision": stored.kb_revision,
        "up_to_date": stored.kb_revision == kb.revision(),
        "online_updates": stored.updates,
        "actions": len(stored.slots),
        "tasks": [n for _, n in used],
        "config": stored.config.__dict__,
        "curve": stored.curve,
        "final_accuracy": float(np.mean(accuracy[-50:])) if accuracy else None,
    }
    if out_dir is not None:
        data["plot"] = str(_plot(stored.curve, out_dir / f"policy{stored.id}-curve.png"))
    if wants_json(ctx, as_json):
        print_json(data)
        return
    c = stored.config
    out.print(
        table(
            f"task-set policy {stored.id}",
            ["", "value"],
            [
                [
                    "trained on KB revision",
                    f"{stored.kb_revision}" + ("" if data["up_to_date"] else " (the KB has changed since)"),
                ],
                ["actions used / slots", f"{len(used)} / {len(stored.slots)}"],
                ["episodes x observations", f"{c.episodes} x {c.episode_length}"],
                ["policy / value LR", f"{c.policy_lr:g} / {c.value_lr:g}"],
                ["clip, gamma, lambda", f"{c.clip:g}, {c.gamma:g}, {c.gae_lambda:g}"],
                ["entropy / value coefficient", f"{c.ent_coef:g} / {c.vf_coef:g}"],
                ["right sets, last 50 episodes", fmt(data["final_accuracy"], 3)],
                ["online updates since", stored.updates],
            ],
        )
    )
    out.print(table("actions", ["action", "task"], [[i, n] for i, n in used], justify_right={"action"}))
    if "plot" in data:
        err.print(f"wrote {data['plot']}")


def _plot(curve: list[dict], path: Path) -> Path:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    acc = np.array([c["accuracy"] for c in curve])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(acc, color="tab:gray", linewidth=0.6, alpha=0.6, label="per episode")
    if len(acc) >= 20:
        ax.plot(
            np.arange(19, len(acc)),
            np.convolve(acc, np.ones(20) / 20, mode="valid"),
            color="tab:blue",
            label="20-episode mean",
        )
    ax.set(
        xlabel="episode",
        ylabel="share of right response sets",
        ylim=(0, 1.02),
        title="task-set policy: isolated learning (PPO)",
    )
    ax.legend(loc="lower right")
    fig.tight_layout()
    output_dir(path.parent)
    with atomic_path(path) as partial:
        fig.savefig(partial, dpi=110)
    plt.close(fig)
    return path


@app.command("tune")
def tune(
    ctx: typer.Context,
    study: Annotated[
        str, typer.Option(help="The study's name; the best settings become the preset of this name.")
    ] = "taskset",
    settings: Annotated[int, typer.Option(min=1, max=100_000, help="How many settings to try in this call.")] = 20,
    episodes: Annotated[int, typer.Option(min=1, max=10**6, help="PPO episodes of each setting.")] = 200,
    seed: Annotated[int, typer.Option(min=0, max=2**32 - 1, help="The policy's and the sampler's seed.")] = 0,
    every: Annotated[int, typer.Option(min=1, max=10**6, help="Episodes between reports to the pruner.")] = 10,
    ranges: Annotated[
        list[str] | None,
        typer.Option(
            "--range", help="Narrow a searched setting: policy_lr=0.0001:0.001 (repeatable; never beyond its space)."
        ),
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Search the task-set PPO's settings with Optuna, as seed 000 did; the best become a preset.

    Each setting trains a policy on four in five of the KB's labelled observations and is
    judged by the share of the fifth it answers with the right response set. A setting behind
    the median of the others is stopped early. `kb build --policy-preset STUDY` trains with the
    best; the study is stored beside the KB (`capa tune show STUDY`).

    Example: capa kb policy tune --settings 30 && capa kb build --retrain-policy --policy-preset taskset
    """
    from capa.commands.common import key_values, progress, reporter
    from capa.rl.taskset.tuning import PolicyTuneSpec, tune_policy

    spec = PolicyTuneSpec(
        study=study, settings=settings, episodes=episodes, seed=seed, every=every, ranges=key_values(ranges, "--range")
    )
    kb = state(ctx).kb()
    with progress() as bar:
        job = bar.add_task(f"tuning the task-set policy ({study})", total=settings)
        summary = tune_policy(kb, spec, progress=reporter(bar, job, "tuning the task-set policy", unit="settings"))
    if wants_json(ctx, as_json):
        print_json(summary)
        return
    rows = [
        [
            t["number"],
            t["state"],
            fmt(t["value"], 3),
            ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in t["params"].items()),
        ]
        for t in summary["settings_tried"]
    ]
    out.print(
        table(
            f"study {study}: the task-set policy, {episodes} episodes a setting",
            ["#", "state", "held-out right", "settings"],
            rows,
            justify_right={"#", "held-out right"},
        )
    )
    best = summary["best"]
    if best is None:
        raise InputError("no setting finished; try more --settings")
    out.print(
        f"best: #{best['number']}, {best['value']:.3f} of held-out observations right; "
        f"capa kb build --retrain-policy --policy-preset {study}",
        highlight=False,
    )
