"""`capa adapt` without labels: provisional tasks, merges, a policy that grows (issue 14, part 1)."""

import json
from collections import Counter
from dataclasses import replace

import numpy as np
import torch
from conftest import write_jsonl

from capa.adapt import adapter as adapt
from capa.adapt import report as adapt_report
from capa.adapt import run as adapt_run
from capa.adapt.steps import voted_parent
from capa.kb import adapt_store
from capa.kb.base import KnowledgeBase
from capa.kb.queries import task_id, task_summaries, top_keywords
from capa.kb.responses import texts_of
from capa.rl.taskset import policy as rl_taskset
from capa.rl.taskset import training as taskset
from capa.rl.taskset.env import PER_TASK, feature_size
from capa.rl.taskset.policy import TaskSetConfig
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

WORLD = SynthConfig(tasks=4, similar=3, unfamiliar=3, train_per_task=40, stream_size=400)


def _trained(tmp_path, max_tasks=64) -> KnowledgeBase:
    kb = KnowledgeBase(f"sqlite:///{tmp_path / 'u.db'}")
    build_from_jsonl(kb, [write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(kb, TaskSetConfig(episodes=60, max_tasks=max_tasks))
    return kb


def _unlabelled(tmp_path, lines):
    """The stream as a robot gets it: keywords only."""
    return write_jsonl(tmp_path / "unlabelled.jsonl", [{"keywords": x["keywords"]} for x in lines])


def test_an_unlabelled_stream_with_more_new_tasks_than_actions_runs_to_the_end(tmp_path):
    kb = _trained(tmp_path, max_tasks=5)  # 4 known tasks, one free action, 6 novel tasks
    lines = list(World(WORLD).lines("stream", sample_seed=1))
    rid = adapt_run.run(kb, _unlabelled(tmp_path, lines))
    with kb.begin() as conn:
        run, steps = adapt_store.get_run(conn, rid), adapt_store.steps(conn, rid)
    assert run["status"] == "done" and len(steps) == 400
    made = {s["new_task"] for s in steps if s["new_task"]}
    assert 1 <= len(made) <= 2 * 6  # not one task per similar observation
    stored = taskset.load(kb)
    assert len(stored.slots) > 5 and stored.config.max_tasks == len(stored.slots)  # it grew
    assert sum(t is not None for t in stored.slots) == 4 + len(made)
    kb.close()


def test_no_feedback_scores_the_labels_but_never_learns_from_them(tmp_path):
    kb = _trained(tmp_path)
    stream = write_jsonl(tmp_path / "s.jsonl", World(WORLD).lines("stream", sample_seed=2))
    rid = adapt_run.run(kb, stream, adapt.AdaptConfig(feedback=False))
    with kb.begin() as conn:
        run, steps = adapt_store.get_run(conn, rid), adapt_store.steps(conn, rid)
        report = adapt_report.evaluate(run, steps, adapt_store.candidate_tasks(conn, rid))
    labels = {x["task"] for x in World(WORLD).lines("stream", sample_seed=2)}
    made = set(report["tasks_made"])
    assert made and not made & labels  # feedback would have named them; nobody did
    assert taskset.load(kb).updates == 0  # and the policy learned nothing from the labels
    assert report["adaptation_accuracy"] is not None and report["adaptation_accuracy"] > 0.6
    made_tasks = report["tasks_made"].values()
    # Tasks made of a handful of borderline frames may be mixed; those with support are pure.
    assert all(t["purity"] is not None and t["purity"] >= 0.5 for t in made_tasks if t["observations"] >= 5)
    weighted = sum(t["purity"] * t["observations"] for t in made_tasks) / sum(t["observations"] for t in made_tasks)
    assert weighted > 0.8
    kb.close()


def test_one_new_task_seen_for_long_makes_one_task_not_a_chain(tmp_path):
    kb = _trained(tmp_path)
    world = World(replace(WORLD, stream_size=2000))  # the same tasks, a longer stream
    novel = next(t for t in world.novel if t.kind == "unfamiliar")
    lines = [x for x in world.lines("stream", sample_seed=3) if x["task"] == novel.name][:60]
    assert len(lines) >= 40
    rid = adapt_run.run(kb, _unlabelled(tmp_path, lines))
    with kb.begin() as conn:
        steps = adapt_store.steps(conn, rid)
        report = adapt_report.evaluate(adapt_store.get_run(conn, rid), steps, adapt_store.candidate_tasks(conn, rid))
    made = [s["new_task"] for s in steps if s["new_task"]]
    assert len(made) == 1, made  # later groups merge into the young task, then it is known
    assert steps[-1]["decision"] == "known" and steps[-1]["counted_task"] == made[0]
    assert report["tasks_made"][made[0]]["observations"] >= 20
    kb.close()


def test_growing_the_policy_keeps_what_it_learned(tmp_path):
    config = TaskSetConfig(max_tasks=4, hidden=8, seed=3)
    torch.manual_seed(0)
    policy = rl_taskset.TaskSetPolicy(feature_size(4), 4, config.hidden)
    trainer = rl_taskset.Trainer(policy, config)
    rng = np.random.default_rng(0)
    obs = rng.random((5, feature_size(4))).astype(np.float32)
    mask = np.array([1, 1, 1, 0], dtype=np.int8)
    for i in range(3):  # some online learning first, so Adam has moments
        trainer.feedback(obs[i], mask, i % 3, 1.0 if i else -1.0)
    grown = rl_taskset.grow(trainer, 8)
    assert grown.config.max_tasks == 8
    wide = np.zeros((5, feature_size(8)), dtype=np.float32)  # the same observations, 4 more empty slots
    wide[:, : PER_TASK * 4] = obs[:, : PER_TASK * 4]
    wide[:, PER_TASK * 8 :] = obs[:, PER_TASK * 4 :]
    with torch.no_grad():
        before_logits = policy.actor(torch.from_numpy(obs))
        after_logits = grown.policy.actor(torch.from_numpy(wide))
        # the old weights sit in the grown net exactly; outputs agree up to the rounding of a longer
        # dot product (BLAS sums the zero-padded row in another order), far below any learned difference
        assert torch.allclose(after_logits[:, :4], before_logits, rtol=0, atol=1e-6)
        assert torch.allclose(
            grown.policy.value(torch.from_numpy(wide)), policy.value(torch.from_numpy(obs)), rtol=0, atol=1e-6
        )
    old_first, new_first = policy.actor[0].weight, grown.policy.actor[0].weight
    assert torch.equal(new_first[:, : PER_TASK * 4], old_first[:, : PER_TASK * 4])
    assert torch.equal(new_first[:, PER_TASK * 8 :], old_first[:, PER_TASK * 4 :])
    assert not new_first[:, PER_TASK * 4 : PER_TASK * 8].any()
    assert torch.equal(grown.policy.actor[-1].weight[:4], policy.actor[-1].weight)
    wide_mask = np.array([1, 1, 1, 0, 1, 0, 0, 0], dtype=np.int8)
    grown.policy.copy_slot(0, 4)
    grown.feedback(wide[3], wide_mask, 4, 1.0)  # it keeps learning, with the new action too
    blob = rl_taskset.to_bytes(grown.policy, grown.config, feature_size(8), grown)
    again, cfg, optim = rl_taskset.from_bytes(blob)
    assert cfg.max_tasks == 8 and optim is not None
    for a, b in zip(again.state_dict().values(), grown.policy.state_dict().values()):
        assert torch.equal(a, b)


def test_the_cli_runs_unlabelled_and_reports_purity(cli, tmp_path):
    train = write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))
    assert cli("kb", "build", str(train)).exit_code == 0
    lines = list(World(WORLD).lines("stream", sample_seed=4))[:120]
    stream = write_jsonl(tmp_path / "stream.jsonl", lines)
    result = cli("adapt", str(stream), "--no-feedback", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["tasks_made"] and report["labelled"] == 120
    assert "purity" in cli("adapt", "--report", "1").stdout


def test_build_continue_policy_keeps_what_adapt_learned(cli, tmp_path, db_url):
    train = write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))
    assert cli("kb", "build", str(train), "--policy-episodes", "60").exit_code == 0
    stream = write_jsonl(tmp_path / "stream.jsonl", list(World(WORLD).lines("stream", sample_seed=5))[:150])
    assert cli("adapt", str(stream)).exit_code == 0
    with KnowledgeBase(db_url) as kb:
        adapted = taskset.load(kb)
    assert sum(t is not None for t in adapted.slots) > 4  # adapt gave its new tasks actions
    result = cli("kb", "build", "--continue-policy", "--policy-episodes", "60", "--json")
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)["policy"]
    assert info["status"] == "continued" and info["continued_from"] == adapted.id
    with KnowledgeBase(db_url) as kb:
        continued = taskset.load(kb)
    assert continued.id != adapted.id and continued.updates == adapted.updates
    assert [t for t in continued.slots if t is not None] == [t for t in adapted.slots if t is not None]
    assert len(continued.curve) == len(adapted.curve) + info["episodes"]  # one curve, continued
    one = cli("kb", "build", "--continue-policy", "--retrain-policy")
    assert one.exit_code == 2 and "give one" in one.output


def test_a_group_judged_known_merges_into_that_task(tmp_path, monkeypatch):
    """Observations of a known task that each looked novel: judged together they are that
    task, so their counts go to it and no task is made."""
    from capa.adapt import adapter as adapt_module
    from capa.novelty.core import KNOWN, Result

    kb = _trained(tmp_path)
    world = World(WORLD)
    known = world.known[0]
    novel = next(t for t in world.novel if t.kind == "unfamiliar")
    lines = [x for x in world.lines("stream", sample_seed=6) if x["task"] == novel.name][:3]
    verdict = Result(words=[], new_words=[], task=known.name, task_index=0, similarity=0.95, decision=KNOWN)
    monkeypatch.setattr(adapt_module, "pooled_verdict", lambda *a, **k: verdict)
    with kb.begin() as conn:
        before = conn.execute(text_sum(known.name)).scalar()
    rid = adapt_run.run(kb, _unlabelled(tmp_path, lines), adapt.AdaptConfig(group_jaccard=0.01))  # one group
    with kb.begin() as conn:
        steps = adapt_store.steps(conn, rid)
        after = conn.execute(text_sum(known.name)).scalar()
        promoted = adapt_store.candidate_tasks(conn, rid)
    assert not any(s["new_task"] for s in steps)
    assert steps[-1]["counted_task"] == known.name and set(promoted.values()) == {known.name}
    pooled = sum(len(set(x["keywords"])) for x in lines)
    assert after - before >= pooled * 0.5  # the three observations' keywords were counted into it
    kb.close()


def text_sum(task_name: str):
    from sqlalchemy import func, select

    from capa.kb.models import Task, TaskKeyword

    return select(func.sum(TaskKeyword.count)).join(Task, Task.id == TaskKeyword.task_id).where(Task.name == task_name)


def test_members_judged_similar_keep_their_parent_though_others_fell_to_unfamiliar(tmp_path):
    """A derived task sharing few words with its parent: some of its observations are judged
    similar to it, some unfamiliar. The task made from them is derived from that parent, and
    transfers from it (its set a copy of the parent's), where pools split by verdict made it
    a parentless "new activity" (issue 25: 2 of 4 similar tasks lost their parent)."""
    kb = _trained(tmp_path)
    with kb.begin() as conn:
        parent = "carrying objects"
        _, top = top_keywords(conn, task_id(conn, parent), 4)
    parent_words = [w for w, _ in top]
    novel = [f"zq{i}" for i in range(9)]
    shares = [4, 1, 4, 1, 1, 4]  # parent words per observation: similar, unfamiliar, similar, ...
    lines = [{"keywords": parent_words[:n] + novel[k % 3 : k % 3 + 6]} for k, n in enumerate(shares)]
    rid = adapt_run.run(kb, write_jsonl(tmp_path / "derived.jsonl", lines))
    with kb.begin() as conn:
        steps = adapt_store.steps(conn, rid)
        made = next(s["new_task"] for s in steps if s["new_task"])
        rows = {r["task"]: r for r in task_summaries(conn)}
        made_texts, parent_texts = texts_of(conn, task_id(conn, made)), texts_of(conn, task_id(conn, parent))
    assert [s["decision"] for s in steps[:3]] == ["similar", "unfamiliar", "similar"]  # as designed
    assert steps[1]["similarity"] < 0.2  # the unfamiliar member shares one word with the parent
    assert rows[made]["parent"] == parent and rows[made]["origin"] == "transfer"
    assert made_texts == parent_texts and made_texts
    # kb tasks counts what adapt assigned: all six went to the made task, none are labelled
    assert (rows[made]["observations"], rows[made]["adapt_labelled"], rows[made]["adapt_unlabelled"]) == (0, 0, 6)
    assert rows[parent]["adapt_unlabelled"] == 0 and rows[parent]["observations"] == WORLD.train_per_task
    kb.close()


def test_a_stray_similar_verdict_does_not_make_a_parent():
    assert voted_parent([7, None, 7]) == 7
    assert voted_parent([None, None, 7]) == 7  # a third of the group is enough
    assert voted_parent([None, None, None, None, 7]) is None
    assert voted_parent([3, 7, 7, None]) == 7
    assert voted_parent([None, None, None]) is None


def test_kb_tasks_counts_labelled_and_unlabelled_observations_adapt_assigned(cli, tmp_path, db_url):
    train = write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))
    assert cli("kb", "build", str(train), "--policy-episodes", "40").exit_code == 0
    lines = [x for x in World(WORLD).lines("stream", sample_seed=5) if x["kind"] == "known"][:40]
    mixed = [x if i % 2 else {"keywords": x["keywords"]} for i, x in enumerate(lines)]  # every other unlabelled
    result = cli("adapt", str(write_jsonl(tmp_path / "mixed.jsonl", mixed)), "--json")
    assert result.exit_code == 0, result.output
    rows = json.loads(cli("kb", "tasks", "--json").stdout)
    kb = KnowledgeBase(db_url)
    with kb.begin() as conn:
        waiting = adapt_store.open_candidates(conn, json.loads(result.stdout)["run"])  # counted nowhere yet
    kb.close()
    assert all(c["label"] is None for c in waiting)  # feedback placed every labelled one
    assert sum(r["adapt_labelled"] for r in rows) == 20
    assert sum(r["adapt_unlabelled"] for r in rows) == 20 - len(waiting) >= 15
    by_task = {r["task"]: r for r in rows}
    for label, n in Counter(x["task"] for x in lines[1::2]).items():  # feedback puts labelled ones where they belong
        assert by_task[label]["adapt_labelled"] == n
    assert all(r["observations"] == WORLD.train_per_task for r in rows)  # the built count is unchanged
    assert "unlabelled" in cli("kb", "tasks").stdout  # a column of the table
