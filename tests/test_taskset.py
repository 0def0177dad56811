"""Response sets, the HRITaskSelect env and the PPO task-set policy (issue 5, parts 1-3)."""

import json

import gymnasium as gym
import numpy as np
import pytest
from conftest import write_jsonl
from gymnasium.utils.env_checker import check_env
from sqlalchemy import select

from capa.core.errors import CapaError
from capa.kb.models import Task
from capa.kb.responses import (
    EXPLORE,
    copy_set,
    ensure_sets,
    import_responses,
    list_sets,
    packaged,
    pick,
    texts_of,
)
from capa.rl.taskset import policy as taskset
from capa.rl.taskset import training as taskset_service
from capa.rl.taskset.env import HRITaskSelect, encode, feature_size
from capa.services.build import build_from_jsonl
from capa.synth.world import RHM_TASKS, SynthConfig, World


def test_every_rhm_task_has_about_ten_packaged_sentences_and_there_is_an_explore_set():
    sets = packaged()
    assert set(RHM_TASKS) <= set(sets) and EXPLORE in sets
    assert all(len(sets[t]) >= 10 and len(set(sets[t])) == len(sets[t]) for t in (*RHM_TASKS, EXPLORE))


def _build(kb, tmp_path, lines, name="train.jsonl"):
    return build_from_jsonl(kb, [write_jsonl(tmp_path / name, lines)])


def test_build_gives_every_task_a_set_packaged_or_templated(kb, tmp_path):
    _build(kb, tmp_path, [{"task": "drinking", "keywords": ["cup"]}, {"task": "juggling", "keywords": ["ball"]}])
    with kb.begin() as conn:
        sets = {s["name"]: s for s in list_sets(conn)}
        assert ensure_sets(conn) == 0  # already complete
    assert sets["drinking"]["origin"] == "package" and sets["drinking"]["responses"] == list(packaged()["drinking"])
    assert sets["juggling"]["origin"] == "template" and len(sets["juggling"]["responses"]) == 10
    assert all("juggling" in t.lower() for t in sets["juggling"]["responses"])
    assert sets[EXPLORE]["task"] is False


def test_import_is_idempotent_and_links_a_set_when_its_task_arrives(kb, tmp_path):
    with kb.begin() as conn:
        first = import_responses(
            conn, [("knitting", "Lovely scarf!"), ("knitting", "Mind the needles."), ("knitting", "Lovely scarf!")]
        )
        again = import_responses(conn, [("knitting", "Lovely scarf!")])
    assert first == {"sets_created": 1, "added": 2, "skipped": 1} and again == {
        "sets_created": 0,
        "added": 0,
        "skipped": 1,
    }
    _build(kb, tmp_path, [{"task": "knitting", "keywords": ["wool"]}])
    with kb.begin() as conn:
        (tid,) = conn.execute(select(Task.id).where(Task.name == "knitting")).scalars()
        texts = texts_of(conn, tid)
        assert texts == ["Lovely scarf!", "Mind the needles."]  # the imported set, not a template
        assert texts_of(conn, None) == list(packaged()[EXPLORE])
    # A sentence is drawn at random from the set, the same for the same seed.
    draws = [pick(texts, np.random.default_rng(7)) for _ in range(3)]
    assert len(set(draws)) == 1 and draws[0] in texts
    rng = np.random.default_rng(0)
    assert {pick(texts, rng) for _ in range(50)} == set(texts)


def test_a_transferred_task_starts_with_a_copy_of_its_parents_set(kb, tmp_path):
    from sqlalchemy import insert

    from capa.kb.models import utcnow

    _build(kb, tmp_path, [{"task": "drinking", "keywords": ["cup"]}])
    with kb.begin() as conn:
        parent = conn.execute(Task.__table__.select().where(Task.name == "drinking")).first().id
        child = conn.execute(
            insert(Task).returning(Task.id),
            {"name": "drinking tea", "origin": "transfer", "parent_id": parent, "created_at": utcnow()},
        ).scalar_one()
        copy_set(conn, parent, child, "drinking tea")
        sets = {s["name"]: s for s in list_sets(conn)}
    assert sets["drinking tea"]["origin"] == "transfer"
    assert sets["drinking tea"]["responses"] == sets["drinking"]["responses"]


def _features(n_tasks=3, rows=40, seed=0):
    """Hand-made observations: the right task's similarity is the highest."""
    rng = np.random.default_rng(seed)
    targets = rng.integers(n_tasks, size=rows)
    sim = rng.uniform(0, 0.5, (rows, n_tasks))
    sim[np.arange(rows), targets] = rng.uniform(0.8, 1.0, rows)

    class S:
        similarity, jaccard, posterior = sim, sim * 0.5, sim / sim.sum(axis=1, keepdims=True)

    obs = encode(S, ["known"] * rows, np.arange(n_tasks), max_tasks=8)
    mask = np.array([1] * n_tasks + [0] * (8 - n_tasks), dtype=np.int8)
    return obs, targets, mask


def test_encode_puts_each_tasks_scores_in_its_slot_and_the_decision_last():
    obs, targets, _ = _features()
    assert obs.shape == (40, feature_size(8)) == (40, 27)
    assert (obs[np.arange(40), 3 * targets] >= 0.8).all()  # s of the right task, in its slot
    assert (obs[:, 9:24] == 0).all()  # free slots are zeros
    assert (obs[:, 24] == 1).all() and (obs[:, 25:] == 0).all()  # "known"


def test_env_passes_the_checker_and_rewards_the_right_set():
    obs, targets, mask = _features()
    env = HRITaskSelect(obs, targets, mask, episode_length=10)
    check_env(env, skip_render_check=True)
    _, info = env.reset(seed=3)
    assert info["action_mask"].tolist() == mask.tolist()
    right = info["target"]
    _, reward, terminated, truncated, info = env.step(right)
    assert reward == 1.0 and not terminated and not truncated
    _, reward, *_ = env.step((info["target"] + 1) % 3)
    assert reward == -1.0
    for _ in range(8):
        *_, terminated, _, _ = env.step(0)
    assert terminated
    # Stream order: `start` replays from there.
    replay = HRITaskSelect(obs, targets, mask, episode_length=5, shuffle=False)
    o, info = replay.reset(options={"start": 7})
    np.testing.assert_array_equal(o, obs[7])
    assert info["target"] == targets[7]


def test_ppo_learns_to_pick_the_most_similar_tasks_set_and_is_seeded():
    obs, targets, mask = _features(rows=200)
    env = HRITaskSelect(obs, targets, mask, episode_length=32)
    config = taskset.TaskSetConfig(episodes=120, max_tasks=8, policy_lr=0.003, value_lr=0.001)
    policy, _, curve = taskset.train(env, config)
    chosen = policy.greedy(obs, np.broadcast_to(mask, (200, 8)))
    assert (chosen == targets).mean() > 0.9
    assert (chosen < 3).all()  # masked slots are never chosen
    assert np.mean([c["accuracy"] for c in curve[-20:]]) > np.mean([c["accuracy"] for c in curve[:20]]) + 0.3
    _, _, again = taskset.train(env, config)
    assert again == curve


def test_copy_slot_and_online_feedback():
    import torch

    obs, _, _ = _features(rows=50)
    policy = taskset.TaskSetPolicy(obs.shape[1], 8)
    policy.copy_slot(1, 5)
    out = policy.actor[-1]
    assert torch.equal(out.weight[5], out.weight[1]) and out.bias[5] == out.bias[1]
    trainer = taskset.Trainer(policy, taskset.TaskSetConfig(max_tasks=8, policy_lr=0.01))
    wide = np.ones(8, dtype=np.int8)
    before = policy.distribution(torch.from_numpy(obs[:1]), torch.ones(1, 8, dtype=torch.bool)).probs[0, 2].item()
    for _ in range(10):
        trainer.feedback(obs[0], wide, 2, -1.0)  # "wrong": its probability falls
    after = policy.distribution(torch.from_numpy(obs[:1]), torch.ones(1, 8, dtype=torch.bool)).probs[0, 2].item()
    assert after < before


def test_pretrain_stores_the_policy_and_a_corrupt_one_is_a_clear_error(kb, tmp_path):
    world = World(SynthConfig(tasks=4, train_per_task=40))
    _build(kb, tmp_path, list(world.lines("train")))
    result = taskset_service.ensure(kb, taskset.TaskSetConfig(episodes=60))
    assert result["status"] == "trained" and result["tasks"] == 4 and result["observations"] == 160
    assert taskset_service.ensure(kb, taskset.TaskSetConfig(episodes=60))["status"] == "up to date"
    stored = taskset_service.load(kb)
    assert len(stored.curve) == 60 and stored.slots[:4] != [None] * 4 and stored.slots[4:] == [None] * 60
    assert stored.mask().sum() == 4
    from capa.kb.models import Policy

    with kb.begin() as conn:
        conn.execute(Policy.__table__.update().values(state=b"not a policy"))
    with pytest.raises(CapaError, match="--retrain-policy"):
        taskset_service.load(kb)


def test_gym_make_builds_the_env_over_a_knowledge_base(db_url, tmp_path):
    from capa.kb.base import KnowledgeBase

    world = World(SynthConfig(tasks=3, train_per_task=20))
    with KnowledgeBase(db_url) as kb:
        _build(kb, tmp_path, list(world.lines("train")))
    env = gym.make("capa/HRITaskSelect-v0", db=db_url, max_tasks=8)
    obs, info = env.reset(seed=0)
    assert obs.shape == (27,) and info["action_mask"].sum() == 3
    stream = write_jsonl(
        tmp_path / "s.jsonl", [ln for ln in World(SynthConfig(tasks=3, stream_size=30)).lines("stream")]
    )
    env = gym.make("capa/HRITaskSelect-v0", db=db_url, jsonl=str(stream), max_tasks=8, shuffle=False, episode_length=5)
    _, info = env.reset()
    assert 0 <= info["target"] < 3  # a known line's own task, a similar line's similar_to task


def test_cli_build_trains_the_policy_and_shows_it(cli, tmp_path):
    lines = list(World(SynthConfig(tasks=3, train_per_task=20)).lines("train"))
    path = write_jsonl(tmp_path / "t.jsonl", lines)
    built = cli("kb", "build", str(path), "--policy-episodes", "20", "--json")
    assert built.exit_code == 0, built.stderr
    assert json.loads(built.stdout)["policy"]["status"] == "trained"
    shown = cli("kb", "policy", "--json", "--out", str(tmp_path / "plots"))
    data = json.loads(shown.stdout)
    assert data["up_to_date"] and len(data["tasks"]) == 3 and len(data["curve"]) == 20
    assert (tmp_path / "plots" / "policy1-curve.png").read_bytes()[:4] == b"\x89PNG"
    assert "--retrain-policy" in cli("kb", "build", str(path)).stderr  # up to date
    no = cli("kb", "build", str(path), "--no-policy", "--json")
    assert "policy" not in json.loads(no.stdout)


def test_cli_responses_import_list_and_bad_files(cli, tmp_path):
    good = write_jsonl(tmp_path / "r.jsonl", [{"task": "knitting", "responses": ["Nice!", "Careful."]}])
    assert json.loads(cli("kb", "responses", "import", str(good), "--json").stdout)["added"] == 2
    listed = json.loads(cli("kb", "responses", "list", "knitting", "--json").stdout)
    assert listed["responses"] == ["Nice!", "Careful."] and listed["origin"] == "import"
    for content, fragment in [
        ("{not json", "not valid JSON"),
        ('{"response": "hi"}', 'needs a "task"'),
        ('{"task": "x", "responses": []}', 'needs "response"'),
    ]:
        bad = tmp_path / "bad.jsonl"
        bad.write_text(content + "\n")
        result = cli("kb", "responses", "import", str(bad))
        assert result.exit_code == 2 and fragment in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert cli("kb", "responses", "list", "nothing").exit_code == 2
    assert "no task-set policy yet" in cli("kb", "policy").stderr


def test_a_small_kb_trains_fewer_episodes_and_a_large_one_the_seeds_500():
    config = taskset.TaskSetConfig()
    assert taskset_service.episodes_for(config, 2) == 50  # the seed's two-line Drinking example
    assert taskset_service.episodes_for(config, 100) == 94  # about 30 draws of each observation
    assert taskset_service.episodes_for(config, 2100) == 500  # the synth KB: the seed's 500
    assert taskset_service.episodes_for(taskset.TaskSetConfig(episodes=20), 2) == 20  # never more than asked


def test_kb_build_says_it_trains_the_policy_and_for_how_long(cli, tmp_path):
    src = write_jsonl(
        tmp_path / "two.jsonl", [{"task": "drinking", "keywords": ["cup"]}, {"task": "walking", "keywords": ["street"]}]
    )
    result = cli("kb", "build", str(src))
    assert result.exit_code == 0, result.stderr
    assert "training the task-set policy" in result.stderr and "50 PPO episodes over 2 labelled" in result.stderr
    assert "--no-policy skips it" in result.stderr
