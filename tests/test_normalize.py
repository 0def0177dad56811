import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import insert, select

from capa.core.errors import CapaError
from capa.kb.base import KnowledgeBase
from capa.kb.models import Keyword, Meta
from capa.kb.normalize import (
    LEGACY_LIST,
    Normaliser,
    active,
    normalize_keywords,
    normalize_phrase,
    normalize_word,
    packaged,
    use,
)
from capa.kb.records import ObservationRecord, keyword_counts
from capa.kb.store import add_observations
from capa.synth.world import RHM_TASKS


def test_plural_case_and_punctuation_are_one_keyword():
    assert normalize_keywords(["Cups", "cup", "cup.", "CUP!"]) == ["cup"] * 4


def test_unicode_is_nfkc_normalised():
    assert normalize_phrase("ＣＵＰＳ") == ("cup",)  # full-width letters
    assert normalize_phrase("cafe\u0301") == normalize_phrase("café")  # combining accent


def test_stop_words_are_dropped_and_phrases_split():
    assert normalize_phrase("The person is drinking a coffee") == ("person", "drink", "coffee")
    assert normalize_phrase("coffee-cup") == ("coffee", "cup")
    assert normalize_phrase("don't") == ()
    assert normalize_keywords(["the", "a", "is", "...", ""]) == []


def test_lemmas_that_are_stop_words_are_dropped_too():
    assert normalize_phrase("was") == ()  # lemma "be"


def test_normalize_word():
    assert normalize_word("Glasses") == "glass"
    assert normalize_word("the") is None
    assert normalize_word("coffee cup") is None


# --- The curated list: words that tell activities apart survive ---------------------------


def test_every_packaged_rhm_task_name_stays_distinct():
    normalised = {name: normalize_phrase(name) for name in RHM_TASKS}
    assert len(set(normalised.values())) == len(RHM_TASKS), normalised
    assert normalised["stairs up"] == ("stair", "up")
    assert normalised["stairs down"] == ("stair", "down")
    assert normalised["opening cans"] == ("open", "can")
    assert normalised["closing cans"] == ("close", "can")
    assert normalised["sitting down"] == ("sit", "down")


def test_direction_and_state_words_are_kept():
    for word in ("up", "down", "on", "off", "in", "out", "open", "can", "over", "under", "back"):
        assert normalize_word(word) == word, word
    # The old list dropped them, so the two stair tasks read the same.
    legacy = packaged(LEGACY_LIST)
    assert legacy.phrase("stairs up") == legacy.phrase("stairs down") == ("stair",)


def test_lemma_exceptions_fix_simplemma_quirks():
    assert normalize_phrase("playing guitar") == ("play", "guitar")  # simplemma: playe
    assert normalize_phrase("closing the can") == ("close", "can")  # simplemma: closing
    assert normalize_phrase("sitting") == ("sit",)
    assert normalize_phrase("watering plants") == ("watering", "plant")  # not "water" (drinking)
    assert normalize_phrase("leaves on shelves") == ("leaf", "on", "shelf")
    assert normalize_phrase("a person drinking water") == ("person", "drink", "water")


def test_vision_model_filler_is_dropped():
    assert normalize_phrase("The image shows a person visible in the background") == ("person", "in")


# --- The list is stored with the KB -----------------------------------------------------------


def _spec(kb):
    with kb.begin() as conn:
        return conn.scalar(select(Meta.value).where(Meta.key == "normaliser"))


def test_the_first_build_stores_the_list_and_detect_uses_it(cli, tmp_path, db_url):
    stops = tmp_path / "stops.txt"
    stops.write_text("# my list\nthe a cup\n")
    train = tmp_path / "t.jsonl"
    train.write_text('{"task": "drinking", "keywords": ["cup", "water", "the"]}\n')
    assert cli("--stopwords", str(stops), "kb", "build", str(train), "--no-policy").exit_code == 0
    with KnowledgeBase(db_url) as kb:
        stored = Normaliser.from_spec(_spec(kb))
        assert stored.stop_words == {"the", "a", "cup"}
        assert active() == stored  # opening the KB bound its list
    # Later commands need no flag: "cup" stays a stop word for this KB.
    found = cli("detect", "--keywords", "cup, water", "--json")
    assert found.exit_code == 0, found.output
    assert '"water"' in found.output
    assert '"cup"' not in found.output


def test_another_list_on_a_built_kb_is_one_clear_error(cli, tmp_path):
    train = tmp_path / "t.jsonl"
    train.write_text('{"task": "drinking", "keywords": ["cup", "water"]}\n')
    assert cli("kb", "build", str(train), "--no-policy").exit_code == 0
    other = tmp_path / "other.txt"
    other.write_text("the a up down\n")
    result = cli("--stopwords", str(other), "detect", "--keywords", "cup")
    assert result.exit_code == 2
    assert "built with another stop list" in result.output and "Traceback" not in result.output
    missing = cli("--stopwords", str(tmp_path / "nope.txt"), "detect", "--keywords", "cup")
    assert missing.exit_code == 2 and "Traceback" not in missing.output


def test_a_kb_from_before_stored_lists_keeps_the_legacy_list(tmp_path):
    url = f"sqlite:///{tmp_path / 'old.db'}"
    with KnowledgeBase(url) as kb, kb.begin() as conn:  # keywords, but no stored list
        conn.execute(insert(Keyword), [{"word": "cup"}])
    with KnowledgeBase(url) as kb:
        assert kb.normaliser == packaged(LEGACY_LIST)
        assert active().phrase("stairs up") == ("stair",)


def test_a_write_in_another_language_is_refused(kb):
    with kb.begin() as conn:
        add_observations(conn, [ObservationRecord(keyword_counts(["cup"]), label="drinking")], "train", count=True)
    use(Normaliser(frozenset({"cup"})))
    with pytest.raises(CapaError, match="another stop list"), kb.begin() as conn:
        add_observations(conn, [ObservationRecord(keyword_counts(["water"]), label="drinking")], "train", count=True)


def _normalise_in_a_new_process(cache: Path, words: list[str]) -> dict:
    code = (
        "import json, sys; from capa.kb.normalize import normalize_keywords; "
        f"out = normalize_keywords({words!r}); "
        "print(json.dumps({'words': out, 'simplemma': 'simplemma' in sys.modules}))"
    )
    env = {**os.environ, "CAPA_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


def test_lemmas_are_remembered_between_processes_and_the_dictionary_is_loaded_only_for_new_words(tmp_path):
    first = _normalise_in_a_new_process(tmp_path, ["cups", "Leaves", "running"])
    assert first == {"words": ["cup", "leaf", "run"], "simplemma": True}
    again = _normalise_in_a_new_process(tmp_path, ["running", "cups"])
    assert again == {"words": ["run", "cup"], "simplemma": False}  # answered from the memo file
    new_word = _normalise_in_a_new_process(tmp_path, ["cups", "bottles"])
    assert new_word == {"words": ["cup", "bottle"], "simplemma": True}


def test_a_damaged_lemma_memo_is_only_a_slower_answer(tmp_path):
    from capa.kb import lemma_memo

    path = lemma_memo.memo_path()
    damaged = tmp_path / path.name
    damaged.write_bytes(b"this is not a database" * 100)
    assert _normalise_in_a_new_process(tmp_path, ["cups", "chairs"])["words"] == ["cup", "chair"]
    assert _normalise_in_a_new_process(tmp_path, ["cups", "chairs"]) == {
        "words": ["cup", "chair"],
        "simplemma": False,
    }  # rebuilt
    unwritable = tmp_path / "file-not-folder"
    unwritable.write_text("x")
    assert _normalise_in_a_new_process(unwritable, ["cups"])["words"] == ["cup"]
