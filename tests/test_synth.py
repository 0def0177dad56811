import itertools

from capa.kb.normalize import normalize_phrase
from capa.synth.world import SCENE_WORDS, SynthConfig, World


def test_same_seed_same_world_and_lines():
    a, b = World(SynthConfig(seed=3)), World(SynthConfig(seed=3))
    assert [t.words for t in a.known] == [t.words for t in b.known]
    assert list(a.lines("stream", 1)) == list(b.lines("stream", 1))
    assert list(a.lines("stream", 1)) != list(a.lines("stream", 2))
    assert [t.words for t in World(SynthConfig(seed=4)).known] != [t.words for t in a.known]


def test_train_holds_known_tasks_and_stream_mixes_all_kinds():
    w = World(SynthConfig(seed=0, train_per_task=10, stream_size=300))
    train = list(w.lines("train"))
    assert len(train) == 14 * 10
    assert {line["kind"] for line in train} == {"known"}
    stream = list(w.lines("stream"))
    kinds = {k: sum(line["kind"] == k for line in stream) for k in ("known", "similar", "unfamiliar")}
    assert all(n > 20 for n in kinds.values())
    known_names = {t.name for t in w.known}
    for line in stream:
        if line["kind"] == "similar":
            assert line["similar_to"] in known_names
        else:
            assert line["similar_to"] is None
        if line["kind"] == "known":
            assert line["task"] in known_names


def test_similar_tasks_add_words_no_known_task_uses():
    w = World(SynthConfig(seed=1))
    known_words = {x for t in w.known for x in t.words} | set(w.pool)
    for task in w.novel:
        new = set(task.words) - known_words
        assert new and (
            task.kind == "unfamiliar"
            or set(task.words) >= set(next(k for k in w.known if k.name == task.similar_to).words)
        )


def test_words_are_already_normalised_and_scene_words_are_shared():
    w = World(SynthConfig(seed=2))
    for line in itertools.islice(w.lines("train"), 200):
        for word in line["keywords"]:
            assert normalize_phrase(word) == (word,)
    for task in w.known:
        assert set(task.words) & set(SCENE_WORDS)
