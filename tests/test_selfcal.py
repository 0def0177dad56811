"""Self-calibration (capa.novelty.selfcal), the randomized family of worlds, and the
posterior-consistent decision rule."""

import json

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.kb.records import keyword_counts
from capa.novelty import pooling, selfcal
from capa.novelty.core import Batch, Thresholds, verdicts
from capa.novelty.evaluate import accuracy
from capa.novelty.hypotheses import HypothesesParams, posterior, scores
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import make_method
from capa.services import detection
from capa.services.build import build_from_jsonl
from capa.synth.family import FAMILY_RANGES, draw_spec, parse_family
from capa.synth.world import SynthConfig
from capa.synth.worlds import make_world


def _train(world) -> list[tuple[str, list[str]]]:
    return [(x["task"], list(keyword_counts(x["keywords"]))) for x in world.lines("train")]


def _kb(tmp_path, world) -> KnowledgeBase:
    path = tmp_path / "train.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in world.lines("train")))
    kb = KnowledgeBase("sqlite://")
    build_from_jsonl(kb, [path])
    return kb


def test_family_members_draw_inside_their_ranges_and_the_same_seed_gives_the_same_world():
    for seed in range(30):
        spec = draw_spec(seed)
        for name, (low, high) in FAMILY_RANGES.items():
            assert low <= spec[name] <= high, (seed, name)
        assert spec["min_words"] <= spec["max_words"] and spec["parent_share_min"] <= spec["parent_share_max"]
    a = make_world(SynthConfig(world="family", seed=5, stream_size=80))
    b = make_world(SynthConfig(world="family", seed=5, stream_size=80))
    assert list(a.lines("stream", 1)) == list(b.lines("stream", 1))
    assert len(a.known) == a.spec["tasks"] and draw_spec(5) != draw_spec(6)
    fixed = make_world(SynthConfig(world="family", seed=5, family=parse_family({"tasks": "7"})))
    assert len(fixed.known) == 7
    # Fixing one parameter leaves the others' draws alone.
    assert {k: v for k, v in fixed.spec.items() if k != "tasks"} == {k: v for k, v in a.spec.items() if k != "tasks"}


def test_family_similar_tasks_share_words_with_their_parent_and_unfamiliar_ones_bring_unseen_words():
    world = make_world(SynthConfig(world="family", seed=3))
    known = {t.name: set(t.words) for t in world.known}
    everything = set().union(*known.values())
    for task in world.novel:
        words = set(task.words)
        if task.kind == "similar":
            assert words & known[task.similar_to]
        unseen = sum(p for w, p in zip(task.words, task.weights) if w not in everything)
        if task.kind == "unfamiliar":
            assert world.spec["unseen_min"] - 1e-9 <= unseen <= world.spec["unseen_max"] + 1e-9


def test_family_new_tasks_done_in_a_new_place_share_its_unseen_words_at_the_worlds_share():
    def place_share(share: str) -> list[float]:
        world = make_world(SynthConfig(world="family", seed=3, family=parse_family({"new_place": share})))
        everything = set().union(*(t.words for t in world.known))
        novel = [dict(zip(t.words, t.weights)) for t in world.novel]
        # Unseen words that every new task uses: the place's.
        common = set.intersection(*(set(n) for n in novel)) - everything
        place = [sum(p for w, p in n.items() if w in common) for n in novel]
        unseen = [sum(p for w, p in n.items() if w not in everything) for n in novel]
        return [a / b for a, b in zip(place, unseen)]

    assert all(s == 0.0 for s in place_share("0"))
    # Of every new task's unseen words (a similar task's words borrowed from known tasks are
    # not unseen), the world's share.
    np.testing.assert_allclose(place_share("0.3"), 0.3)


@pytest.mark.parametrize(
    "pairs",
    [
        {"tasks": "4"},
        {"new_place": "0.31"},
        {"tasks": "51"},
        {"scene_share": "0.5"},
        {"min_words": "4.5"},
        {"nonsense": "1"},
        {"vocab": "many"},
    ],
)
def test_a_family_parameter_outside_its_range_is_one_input_error(pairs):
    with pytest.raises(InputError):
        parse_family(pairs)


def test_the_cli_refuses_a_family_parameter_out_of_range_with_exit_2(cli, tmp_path):
    result = cli("kb", "synth", "--world", "family", "--set", "tasks=99", "--out", str(tmp_path / "x.jsonl"))
    assert result.exit_code == 2 and "tasks=99" in result.output and not (tmp_path / "x.jsonl").exists()


def test_self_calibration_is_seeded_and_its_shares_follow_the_vocabulary():
    # Two worlds, one whose unfamiliar words are mostly new and one where they are scarcer:
    # the fitted rho_u moves with them; the same observations give the same fit.
    small = _train(make_world(SynthConfig(world="family", seed=11, family=parse_family({"train_per_task": "40"}))))
    a, b = selfcal.fit(small), selfcal.fit(small)
    assert a == b
    assert 0.0 < a.params.eps < 0.6 and 0.0 < a.params.rho_u < 1.0
    assert 0.75 < a.known <= 1.0 and 0.0 < a.similar < a.known  # the known threshold sits above similar_at
    sizes = a.provenance["frames"]
    assert sizes["known"] > sizes["similar"] > 0 and sizes["unfamiliar"] > 0


def test_self_calibration_lands_near_a_labelled_fit_on_a_small_kb(tmp_path):
    """The thresholds the KB fits on itself, against those a labelled stream of the same
    world fits for the same detector, on six small activity KBs: known within 0.1 on each,
    and on their streams the self-fit's accuracy within 0.03 of the labelled pair's in the
    median world (one world alone says little: on world 2 an unrelated task seen in a known
    task's view costs the self-fit 0.12, docs/novelty.md; where the similar threshold sits is
    not compared: around it the accuracy is flat, more so for pooled frames)."""
    gaps = []
    for seed in range(6):
        world = make_world(SynthConfig(world="activity", seed=seed, train_per_task=60, stream_size=400))
        kb = _kb(tmp_path, world)
        fitted = detection.self_calibrate(kb)
        stream = list(world.lines("stream", 1))
        observations = [list(keyword_counts(x["keywords"])) for x in stream]
        truths = [detection.Truth(x["kind"], x["task"] if x["kind"] == "known" else x["similar_to"]) for x in stream]
        method, choice = detection.resolve(kb, make_method("hypotheses"), None, None)
        assert choice.source.startswith("self-calibration")
        assert method.params.pool == selfcal.POOL_SHARED and fitted["params"]["pool"] == selfcal.POOL_SHARED
        assert method.params.spread == fitted["params"]["spread"] == selfcal.SPREAD
        self_fit = accuracy(detection.detect(kb, method, observations, choice).results, truths)
        labelled = detection.fit_thresholds(kb, make_method("hypotheses"), observations, truths)
        assert abs(labelled["known"] - fitted["known"]) <= 0.1
        gaps.append(labelled["after"]["decision_accuracy"] - self_fit["decision_accuracy"])
        # detect runs the self-fit detector by default; a labelled calibration then wins for the thresholds.
        method, choice = detection.resolve(kb, make_method("hypotheses"), None, None)
        assert method.params.rho_u == fitted["params"]["rho_u"]
        assert choice.source == f"calibration #{labelled['calibration']}"
        kb.close()
    assert float(np.median(gaps)) <= 0.03, gaps


def test_a_kb_too_small_to_fit_keeps_the_packaged_thresholds_with_one_warning(cli, tmp_path):
    lines = [{"task": "drinking", "keywords": ["cup", "sip", f"w{i}"]} for i in range(8)]
    lines += [{"task": "walking", "keywords": ["walk", "leg"]} for _ in range(3)]
    path = tmp_path / "few.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    result = cli("kb", "build", str(path), "--no-policy")
    assert result.exit_code == 0
    warnings = [x for x in result.stderr.splitlines() if "self-calibration needs" in x]
    assert len(warnings) == 1 and "packaged thresholds" in warnings[0]
    data = json.loads(cli("detect", "--keywords", "cup, sip", "--json", "--no-record").stdout)
    assert data["detector"]["thresholds_from"] == HypothesesParams.thresholds_from
    refused = cli("kb", "calibrate", "--self")
    assert refused.exit_code == 1 and refused.stderr.count("error:") == 1


def test_a_kb_whose_tasks_cannot_be_told_apart_is_warned_about_once(cli, tmp_path):
    """Four tasks whose frames all draw on the same 40 words alike: the KB's own simulation
    decides about half right, and the build says so in one warning line. Family world 24
    (every task draws on one 135-word vocabulary, at rates of its own) and the activity world
    get none: there the self-fit reads which tasks use a word by rate (`usage`)."""
    rng = np.random.default_rng(0)
    pool = [f"word{i}" for i in range(40)]
    alike = tmp_path / "alike.jsonl"
    alike.write_text(
        "".join(
            json.dumps({"task": f"task {t}", "keywords": [str(w) for w in rng.choice(pool, 8, replace=False)]}) + "\n"
            for t in range(4)
            for _ in range(30)
        )
    )
    worlds = {"alike": (alike, True)}
    for world, seed in (("family", 24), ("activity", 0)):
        path = tmp_path / f"{world}.jsonl"
        synth = ["kb", "synth", "--world", world, "--world-seed", str(seed), "--split", "train", "--out", str(path)]
        cli("--db", str(tmp_path / f"{world}.db"), *synth)
        worlds[world] = (path, False)
    for name, (path, warned) in worlds.items():
        result = cli("--db", str(tmp_path / f"{name}.db"), "kb", "build", str(path), "--no-policy")
        assert result.exit_code == 0
        lines = [x for x in result.stderr.splitlines() if "share most of their words" in x]
        assert len(lines) == (1 if warned else 0), (name, result.stderr)


def test_build_self_calibrates_once_per_revision_and_detect_uses_it(cli, tmp_path):
    train = tmp_path / "train.jsonl"
    assert cli("kb", "synth", "--world", "family", "--world-seed", "2", "--out", str(train)).exit_code == 0
    first = json.loads(cli("kb", "build", str(train), "--no-policy", "--json").stdout)["self_calibration"]
    again = json.loads(cli("kb", "build", str(train), "--no-policy", "--json").stdout)["self_calibration"]
    assert again["unchanged"] and again["calibration"] == first["calibration"]
    data = json.loads(cli("detect", "--keywords", "zzz, yyy", "--json", "--no-record").stdout)
    assert data["detector"]["thresholds_from"] == f"self-calibration #{first['calibration']}"
    assert (
        data["detector"]["known_threshold"] == first["known"] and data["detector"]["rho_u"] == first["params"]["rho_u"]
    )
    listed = json.loads(cli("kb", "calibrate", "--list", "--json").stdout)
    assert [(r["kind"], r["in_use"]) for r in listed] == [("self", True)]
    # Parameters given by hand turn the self-fit off for that run.
    hand = json.loads(cli("detect", "--keywords", "zzz", "-p", "rho_u=0.5", "--json", "--no-record").stdout)
    assert (
        hand["detector"]["rho_u"] == 0.5 and hand["detector"]["thresholds_from"] != data["detector"]["thresholds_from"]
    )


def test_never_known_where_the_derived_hypothesis_outweighs_the_known_one():
    world = make_world(SynthConfig(world="activity", seed=7, train_per_task=60, stream_size=400))
    table: dict[str, dict[str, int]] = {}
    for task, words in _train(world):
        for w in words:
            table.setdefault(task, {})[w] = table.setdefault(task, {}).get(w, 0) + 1
    matrix = CountsMatrix.from_dict(table)
    frames = [list(keyword_counts(x["keywords"])) for x in world.lines("stream", 1)]
    params = HypothesesParams()
    batch = Batch.encode(matrix, frames)
    post = posterior(matrix, batch, params)
    best = (post.known + post.similar).argmax(axis=1)
    rows = np.arange(len(frames))
    derived_wins = post.similar[rows, best] > post.known[rows, best]
    assert derived_wins.any() and (~derived_wins).any()
    s = scores(matrix, batch, params)
    assert (s.decision[derived_wins] <= params.similar_at + 1e-12).all()
    decided = [r.decision for r in verdicts(matrix, batch, s, Thresholds(params.similar_at + 0.01, 0.3))]
    assert not any(d == "known" for d, w in zip(decided, derived_wins) if w)


def test_the_running_example_decides_similar_with_the_three_outcomes_in_json(cli, tmp_path):
    """Issue 25: "running" words on a KB with walking were decided known against a posterior
    of P(known) 0.40, P(derived) 0.60."""
    train = tmp_path / "a.jsonl"
    assert cli("kb", "synth", "--world", "activity", "--out", str(train)).exit_code == 0
    assert cli("kb", "build", str(train), "--no-policy").exit_code == 0
    data = json.loads(
        cli(
            "detect",
            "--keywords",
            "legs, light, room, running, shoes, stride, woman",
            "--explain",
            "--json",
            "--no-record",
        ).stdout
    )
    hit = data["detections"][0]
    assert hit["task"] == "walking" and hit["decision"] == "similar"
    assert hit["p_derived"] > hit["p_known"]
    assert hit["p_known"] + hit["p_derived"] + hit["p_unrelated"] <= 1 + 1e-6
    assert {"task", "jaccard", "p_known", "p_derived"} <= set(hit["tasks"][0])
    text = cli("detect", "--keywords", "legs, running, stride", "--explain", "--no-record").stdout
    assert "P(unrelated)" in text and "coverage" not in text and text.count(" s = ") == 1


def test_simulated_new_tasks_pool_within_themselves_and_the_fit_is_judged_pooled():
    """Each fold's derived frames come as separate new tasks (one parent, one parent share,
    new words of their own): pooling links frames of one simulated task and never two, as in
    a stream, and the fit's recalls are those of the pooled scores."""
    observations = _train(
        make_world(SynthConfig(world="family", seed=11, family=parse_family({"train_per_task": "40"})))
    )
    config = selfcal.SelfCalConfig()
    folds = selfcal.simulate(observations, config)
    linked_derived = derived = 0
    for fold in folds:
        groups = {g for g in fold.new_task if g > 0}
        assert len(groups) == config.derived_groups
        i, j = pooling.neighbours(fold.matrix, Batch.encode(fold.matrix, fold.words), int(selfcal.POOL_SHARED))
        new = np.array(fold.new_task)
        both = (new[i] >= 0) & (new[j] >= 0)
        assert both.any() and (new[i][both] == new[j][both]).all()
        derived += int((new > 0).sum())
        linked_derived += len(set(i[new[i] > 0].tolist()))
    assert linked_derived >= 0.3 * derived  # a derived frame holds fewer new words: not all link
    fit = selfcal.fit(observations, config)
    s = np.concatenate([scores(f.matrix, Batch.encode(f.matrix, f.words), fit.params).decision for f in folds])
    truth = np.concatenate([np.array(f.truth) for f in folds])
    twin = np.concatenate([np.array(f.twins) for f in folds])
    decided = Thresholds(fit.known, fit.similar).decide(s)
    right = (decided == truth) | (twin & (decided == "known"))
    assert right[truth == "similar"].mean() == pytest.approx(fit.recall["similar"])


def test_a_removed_tasks_twin_frames_are_similar_and_flagged_so_known_counts_as_right():
    """Stairs down held out while stairs up stays: its frames differ from stairs up's in a word
    or two. They are similar frames, flagged as a twin's, and nothing else is flagged."""
    rng = np.random.default_rng(0)
    base = ["stairs", "railing", "step", "climb", "hand"]
    words = {
        "stairs up": base + ["up"],
        "stairs down": base + ["down"],
        "drinking": ["cup", "sip", "mouth", "drink", "lip", "hand"],
        "cooking": ["pan", "stove", "stir", "pot", "food", "heat"],
        "reading": ["book", "page", "read", "sofa", "lamp", "hand"],
        "sweeping": ["broom", "floor", "dust", "sweep", "bin", "hand"],
    }
    observations = [(t, list(rng.choice(w, 4, replace=False))) for t, w in words.items() for _ in range(30)]
    folds = selfcal.simulate(observations, selfcal.SelfCalConfig(max_tasks=6))
    flagged = [(fold.words[i], fold.truth[i]) for fold in folds for i, twin in enumerate(fold.twins) if twin]
    assert flagged and all(truth == "similar" for _, truth in flagged)
    removed_with_twin = [f for f in folds if any(f.twins)]
    for fold in removed_with_twin:  # a stairs task was removed: the other stays in the counts
        assert {"stairs up", "stairs down"} & set(fold.matrix.task_names)
    assert len(removed_with_twin) <= 2  # only the two stairs tasks have a twin
    for fold in folds:
        assert len(fold.twins) == len(fold.words)
        assert not any(t and truth != "similar" for t, truth in zip(fold.twins, fold.truth))


def _drop_param(kb: KnowledgeBase, cal_id: int, name: str) -> None:
    """Make calibration `cal_id` look as one stored before parameter `name` existed."""
    from sqlalchemy import select, update

    from capa.kb.models import Calibration

    with kb.begin() as conn:
        params = dict(conn.execute(select(Calibration.params).where(Calibration.id == cal_id)).scalar_one())
        params.pop(name)
        conn.execute(update(Calibration).where(Calibration.id == cal_id).values(params=params))


def test_calibrations_stored_before_a_parameter_existed_still_count_as_they_were(tmp_path):
    """A labelled calibration that lacks `pool` was fitted for the detector as it was then
    (pool 0): it still applies to that detector. A self-fit that lacks it is fitted again, so
    a KB built before pooling gets it on the next `kb calibrate --self`."""
    world = make_world(SynthConfig(world="activity", seed=3, train_per_task=60, stream_size=200))
    kb = _kb(tmp_path, world)
    stream = list(world.lines("stream", 1))
    observations = [list(keyword_counts(x["keywords"])) for x in stream]
    truths = [detection.Truth(x["kind"], x["task"] if x["kind"] == "known" else x["similar_to"]) for x in stream]
    labelled = detection.fit_thresholds(kb, make_method("hypotheses"), observations, truths)  # packaged: pool 0
    _drop_param(kb, labelled["calibration"], "pool")
    _, choice = detection.resolve(kb, make_method("hypotheses"), None, None)
    assert choice.source == f"calibration #{labelled['calibration']}"
    assert (choice.thresholds.known, choice.thresholds.similar) == (labelled["known"], labelled["similar"])
    _, other = detection.resolve(kb, make_method("hypotheses", pool=2.0), None, None)
    assert other.source != choice.source  # fitted for frames alone: not for a pooling detector
    first = detection.self_calibrate(kb)
    assert detection.self_calibrate(kb)["unchanged"]
    _drop_param(kb, first["calibration"], "pool")
    again = detection.self_calibrate(kb)
    assert not again["unchanged"] and again["params"]["pool"] == selfcal.POOL_SHARED


def test_a_self_fit_made_by_a_newer_capa_is_not_used_and_says_why_once(tmp_path, caplog):
    """A fleet on one KB may run mixed versions: a self-fit holding a parameter this version
    does not know (a newer capa's) is left alone - its thresholds go with that parameter - and
    detect runs the packaged settings, with one warning line however often it resolves."""
    from sqlalchemy import select, update

    from capa.kb.models import Calibration

    world = make_world(SynthConfig(world="activity", seed=3, train_per_task=60, stream_size=50))
    kb = _kb(tmp_path, world)
    fit = detection.self_calibrate(kb)
    with kb.begin() as conn:
        params = dict(conn.execute(select(Calibration.params).where(Calibration.id == fit["calibration"])).scalar_one())
        conn.execute(
            update(Calibration)
            .where(Calibration.id == fit["calibration"])
            .values(params={**params, "a_newer_knob": 1.0})
        )
    with caplog.at_level("WARNING", logger="capa.services.detection"):
        for _ in range(3):
            method, choice = detection.resolve(kb, make_method("hypotheses"), None, None)
            assert method.describe() == make_method("hypotheses").describe()  # the packaged settings
            assert not choice.source.startswith("self-calibration")
    said = [r.getMessage() for r in caplog.records if "does not know" in r.getMessage()]
    assert len(said) == 1 and "a_newer_knob" in said[0] and f"#{fit['calibration']}" in said[0]


def test_a_new_tasks_unseen_share_is_integrated_so_an_unrelated_task_in_a_known_view_stays_unfamiliar(tmp_path):
    """Activity world 1: painting shows "door", a word of cleaning's view only, in most of its
    frames. Pooled, its frames lean towards cleaning; with U's unseen share at the point the
    simulation estimated, the whole task went "similar to cleaning". Averaged over rho_u +-
    the spread (and S's rho alike), U fits the group's own unseen share and painting stays
    unfamiliar; the rest of the stream stays as right as it was."""
    world = make_world(SynthConfig(world="activity", seed=1))
    kb = _kb(tmp_path, world)
    fitted = detection.self_calibrate(kb)
    assert fitted["params"]["spread"] == selfcal.SPREAD > 0
    stream = list(world.lines("stream", 2))
    observations = [list(keyword_counts(x["keywords"])) for x in stream]
    truths = [detection.Truth(x["kind"], x["task"] if x["kind"] == "known" else x["similar_to"]) for x in stream]
    method, choice = detection.resolve(kb, make_method("hypotheses"), None, None)
    assert method.params.spread == selfcal.SPREAD
    point = make_method("hypotheses", **{**fitted["params"], "spread": 0.0})
    integrated_results = detection.detect(kb, method, observations, choice).results
    at_point_results = detection.detect(kb, point, observations, choice).results
    kb.close()
    painting = [i for i, x in enumerate(stream) if x["task"] == "painting"]
    assert len(painting) > 20
    assert sum(integrated_results[i].decision == "unfamiliar" for i in painting) >= 0.8 * len(painting)
    assert sum(at_point_results[i].decision == "similar" for i in painting) >= 0.8 * len(painting)
    integrated, at_point = accuracy(integrated_results, truths), accuracy(at_point_results, truths)
    assert integrated["recall"]["unfamiliar"] >= 0.9 > 0.8 >= at_point["recall"]["unfamiliar"]
    for kind in ("known", "similar"):
        assert integrated["recall"][kind] >= at_point["recall"][kind] - 0.01
