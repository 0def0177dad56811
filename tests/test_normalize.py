from capa.kb.normalize import normalize_keywords, normalize_phrase, normalize_word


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
