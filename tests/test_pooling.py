"""Evidence pooled over a batch's frames of one new task (`capa.novelty.pooling`)."""

from __future__ import annotations

import numpy as np
import pytest

from capa.core.errors import InputError
from capa.novelty import pooling
from capa.novelty.core import Batch, Thresholds, verdicts
from capa.novelty.hypotheses import HypothesesParams, grid_likelihoods, likelihoods, log_prior, scores
from capa.novelty.matrix import CountsMatrix
from capa.novelty.methods import make_method

TABLES = {
    "drinking": {"cup": 20, "drink": 18, "sip": 12, "room": 20, "person": 20},
    "walking": {"walk": 20, "shoe": 15, "street": 12, "room": 20, "person": 20},
    "reading": {"book": 20, "page": 16, "lamp": 10, "room": 20, "person": 20},
    "typing": {"keyboard": 20, "screen": 15, "desk": 12, "room": 20, "person": 20},
}
# Eating: a cup (drinking's word) in every frame, the rest words the KB has never seen.
EATING = [
    ["cup", "fork", "plate", "chew", "room"],
    ["cup", "fork", "bread", "chew", "person"],
    ["cup", "plate", "bread", "napkin", "room"],
    ["cup", "fork", "napkin", "plate", "person"],
]
THRESHOLDS = Thresholds(0.79, 0.34)


@pytest.fixture
def matrix():
    return CountsMatrix.from_dict(TABLES)


def test_frames_are_neighbours_when_they_share_two_unseen_words(matrix):
    # Unseen words shared: 0-1 fork, chew; 0-3 fork, plate; 2-3 plate, napkin; 0-2 plate;
    # 1-2 bread; 1-3 fork. Known words (cup, room, person) do not count.
    i, j = pooling.neighbours(matrix, Batch.encode(matrix, EATING), 2)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 3), (1, 0), (2, 3), (3, 0), (3, 2)]
    # At one shared word every pair would do, but one word of three a frame is neither much of
    # the pair (Jaccard 1/5 < 1/3) nor specific (plate in 3 of the 4 frames: log(4/3) < log 4).
    i, j = pooling.neighbours(matrix, Batch.encode(matrix, EATING), 1)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 3), (1, 0), (2, 3), (3, 0), (3, 2)]
    assert len(pooling.neighbours(matrix, Batch.encode(matrix, [["cup", "room"], ["cup", "room"]]), 1)[0]) == 0


# Two new tasks done in one new place: oven and tile, words the KB has never seen, in every frame.
NEW_PLACE = [
    ["fork", "plate", "chew", "oven", "tile"],
    ["fork", "plate", "bread", "oven", "tile"],
    ["pan", "stir", "stove", "oven", "tile"],
    ["pan", "stir", "pot", "oven", "tile"],
]


def test_frames_sharing_only_the_batchs_common_new_words_are_not_neighbours(matrix):
    """Eating and cooking frames share oven and tile: every frame holds them (log(4/4) = 0, not
    specific) and they are 2 of the pair's 8 unseen words (Jaccard 1/4 < 1/3): not one task.
    Two eating frames share 4 of their 6 (Jaccard 2/3): one task."""
    i, j = pooling.neighbours(matrix, Batch.encode(matrix, NEW_PLACE), 2)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (1, 0), (2, 3), (3, 2)]


def test_two_frames_sharing_words_rare_in_the_batch_are_neighbours_though_they_share_little(matrix):
    """Frames 0 and 1 share two of their twelve unseen words (Jaccard 1/6), but only they hold
    them among the batch's 8 frames with unseen words: 2 log(8/2) = 2.77 >= log 8 = 2.08."""
    batch = [["q1", "q2", *(f"u{k}" for k in range(5))], ["q1", "q2", *(f"v{k}" for k in range(5))]]
    batch += [[f"w{k}", "cup"] for k in range(6)]
    i, j = pooling.neighbours(matrix, Batch.encode(matrix, batch), 2)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (1, 0)]
    # The same two frames in a batch where q1 and q2 are everywhere: not specific any more.
    common = batch[:2] + [["q1", "q2", f"w{k}", f"x{k}", f"y{k}", f"z{k}"] for k in range(6)]
    i, j = pooling.neighbours(matrix, Batch.encode(matrix, common), 2)
    assert (0, 1) not in set(zip(i.tolist(), j.tolist()))


def test_a_frame_is_judged_on_its_evidence_plus_its_neighbours(matrix):
    batch = Batch.encode(matrix, EATING)
    values = np.arange(8.0).reshape(4, 2)
    total, count = pooling.summed(values, pooling.neighbours(matrix, batch, 2))
    assert count.tolist() == [2, 1, 1, 2]
    np.testing.assert_array_equal(total[0], values[0] + values[1] + values[3])
    np.testing.assert_array_equal(total[2], values[2] + values[3])


def test_neighbours_summed_in_runs_equal_the_sum_pair_by_pair(monkeypatch):
    """Many frames, pairs in any order, frames with none, and columns in several blocks."""
    rng = np.random.default_rng(7)
    values = rng.normal(size=(50, 37))
    i = rng.integers(0, 40, size=300)  # frames 40-49 have no neighbour
    j = rng.integers(0, 50, size=300)
    monkeypatch.setattr(pooling, "_BLOCK", 4096)  # 300 pairs: blocks of 13 columns
    total, count = pooling.summed(values, (i, j))
    expected = values.copy()
    for a, b in zip(i, j):
        expected[a] += values[b]
    np.testing.assert_allclose(total, expected, rtol=0, atol=1e-12)
    assert count.tolist() == np.bincount(i, minlength=50).tolist()
    empty = np.zeros(0, dtype=np.int64)
    np.testing.assert_array_equal(pooling.summed(values, (empty, empty))[0], values)


def test_a_batchs_neighbours_are_found_once_for_the_matrix_it_was_encoded_against(matrix):
    batch = Batch.encode(matrix, EATING)
    first = pooling.neighbours(matrix, batch, 2)
    assert pooling.neighbours(matrix, batch, 2) is first  # the self-fit's 15 settings a fold
    other = CountsMatrix.from_dict({**TABLES, "eating": {"fork": 3, "plate": 3}})
    again = pooling.neighbours(other, batch, 2)  # fork and plate known there: found anew
    assert again is not first and pooling.neighbours(matrix, batch, 2) is not first


def test_a_new_task_too_weak_frame_by_frame_is_found_derived_as_a_group(matrix):
    """Each eating frame alone: log P(W|S_drinking) - log P(W|U) = 0.69 (lambda integrated
    over its grid), less than the prior's log(0.2 / (0.3 / 4)) = 0.98 against it: unfamiliar.
    Frame 0 with its two neighbours, lambda shared by the three: per grid lambda the frame's
    S - U is d = 1.438, 1.170, 0.806, 0.313, -0.372, -1.387, so the group's is
    log mean exp(3 d) = 3.01; 3.01 - 0.98 = 2.03, P(S) = 0.883 and s = 0.66: similar to drinking."""
    batch = Batch.encode(matrix, EATING)
    alone = HypothesesParams(breadth=1.0)
    known, similar, unrelated = likelihoods(matrix, batch, alone)
    np.testing.assert_allclose(similar[:, 0] - unrelated, 0.69, atol=0.005)
    per_share, unrelated = grid_likelihoods(matrix, batch, alone)
    d = per_share[1:, 0, 0] - unrelated[0, 0]  # U at its one unseen share (no spread)
    np.testing.assert_allclose(d, [1.438, 1.170, 0.806, 0.313, -0.372, -1.387], atol=0.001)
    group = np.log(np.exp(3 * d).mean())
    assert group == pytest.approx(3.01, abs=0.005)
    prior = log_prior(alone, matrix.n_tasks)
    assert prior[-1] - prior[matrix.n_tasks] == pytest.approx(np.log(0.2 / (0.3 / 4)))
    judged = verdicts(matrix, batch, scores(matrix, batch, alone), THRESHOLDS)
    assert [r.decision for r in judged] == ["unfamiliar"] * 4
    pooled = HypothesesParams(breadth=1.0, pool=2)
    judged = verdicts(matrix, batch, scores(matrix, batch, pooled), THRESHOLDS)
    assert [r.decision for r in judged] == ["similar"] * 4
    assert {r.task for r in judged} == {"drinking"}
    assert [r.pooled_with for r in judged] == [2, 1, 1, 2]
    odds = np.exp(group - (prior[-1] - prior[matrix.n_tasks]))
    assert judged[0].outcomes is not None
    assert judged[0].outcomes["p_derived"] == pytest.approx(odds / (1 + odds), abs=0.002)
    assert judged[0].outcomes["p_derived"] == pytest.approx(0.883, abs=0.002)
    assert judged[0].as_dict()["pooled_with"] == 2


def test_a_frame_without_neighbours_scores_as_alone(matrix):
    lone = [EATING[0], ["book", "page", "lamp", "person"]]
    batch = Batch.encode(matrix, lone)
    alone = scores(matrix, batch, HypothesesParams(breadth=1.0))
    pooled = scores(matrix, batch, HypothesesParams(breadth=1.0, pool=2))
    np.testing.assert_array_equal(alone.decision, pooled.decision)
    one = Batch.encode(matrix, EATING[:1])
    assert scores(matrix, one, HypothesesParams(pool=2)).decision == pytest.approx(
        scores(matrix, one, HypothesesParams()).decision
    )


def test_alone_turns_pooling_off_and_pool_is_checked():
    method = make_method("hypotheses", pool=2.0)
    assert method.alone().params.pool == 0 and method.params.pool == 2
    assert make_method("paper").alone() == make_method("paper")
    for bad in (0.5, 1.5, -1.0):
        with pytest.raises(InputError, match="pool must be 0"):
            HypothesesParams(pool=bad)


def test_detect_pools_a_batch_on_the_kbs_own_fit_and_alone_turns_it_off(cli, tmp_path):
    import json

    train, stream = tmp_path / "train.jsonl", tmp_path / "stream.jsonl"
    assert cli("kb", "synth", "--out", str(train), "--per-task", "40").exit_code == 0
    assert cli("kb", "build", str(train), "--no-policy").exit_code == 0
    assert (
        cli("kb", "synth", "--split", "stream", "--size", "200", "--sample-seed", "1", "--out", str(stream)).exit_code
        == 0
    )
    pooled = json.loads(cli("detect", "--observations", str(stream), "--no-record", "--json").stdout)
    assert pooled["detector"]["pool"] == 2 and pooled["detector"]["thresholds_from"].startswith("self-calibration")
    shared = [d for d in pooled["detections"] if d["pooled_with"]]
    assert shared and all(len(d["new_keywords"]) >= 2 for d in shared)
    alone = json.loads(cli("detect", "--observations", str(stream), "--no-record", "--json", "--alone").stdout)
    assert (
        alone["detector"]["pool"] == 0 and alone["detector"]["thresholds_from"] == pooled["detector"]["thresholds_from"]
    )
    assert not any(d["pooled_with"] for d in alone["detections"])
    assert [d["decision"] for d in alone["detections"]] != [d["decision"] for d in pooled["detections"]]
    text = cli("detect", "--observations", str(stream), "--no-record").stdout
    assert f"{len(shared)} of 200 judged with the frames that share" in text
