"""One observation model for a JSONL line and serve's POST body: the same rules, the same lines."""

import httpx
import pytest
from conftest import write_jsonl
from pydantic import ValidationError
from test_serve import WORLD, known_words

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.kb.incoming import MAX_COUNTED_WORDS, MAX_PHRASES, Observation, ObservationLine, one_line
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.serve.app import create_app
from capa.serve.background import BackgroundServer
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.services.jsonl import parse_line
from capa.synth.world import World


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """One KB and one server for the module: the refusals store nothing."""
    folder = tmp_path_factory.mktemp("incoming")
    kb = KnowledgeBase(f"sqlite:///{folder / 'serve.db'}")
    build_from_jsonl(kb, [write_jsonl(folder / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(kb, TaskSetConfig(episodes=50))
    running = BackgroundServer(create_app(Service(kb), None))
    yield kb, running
    running.stop()
    kb.close()


def jsonl_error(line: str) -> str:
    with pytest.raises(InputError) as err:
        parse_line(line, "train.jsonl:7", need_task=False)
    message = str(err.value)
    assert message.startswith("train.jsonl:7: ")
    return message.removeprefix("train.jsonl:7: ")


@pytest.mark.parametrize(
    "body",
    [
        '{"keywords": "cup"}',
        '{"keywords": []}',
        '{"keywords": ["cup", 3]}',
        '{"keywords": {"cup": 1.5}}',
        '{"keywords": {"cup": -1}}',
        '{"keywords": {"cup": true}}',
        '{"keywords": ["' + "z" * 201 + '"]}',
        '{"keywords": [' + ", ".join(['"cup"'] * (MAX_PHRASES + 1)) + "]}",
        '{"keywords": ["cup"], "clip": 3}',
        '{"clip": "cam0"}',
    ],
)
def test_a_line_and_a_post_are_refused_with_the_same_words(served, body):
    said = jsonl_error(body)
    r = httpx.post(f"{served[1].url}/observations", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json() == {"error": said}
    assert "\n" not in said and "Traceback" not in said


def test_the_rules_worked_by_hand():
    assert jsonl_error('{"keywords": "cup"}') == "'keywords' must be a list of strings or a {word: count} object"
    assert jsonl_error('{"keywords": []}') == "'keywords' must have at least 1 item"
    many = '{"keywords": [' + ", ".join(['"cup"'] * 1001) + "]}"
    assert jsonl_error(many) == "'keywords' must have at most 1000 items (1001 given)"
    assert "201 characters" in jsonl_error('{"keywords": ["' + "z" * 201 + '"]}')
    assert jsonl_error('{"keywords": ["cup"], "task": "  "}') == "'task' must be a non-empty string"
    assert jsonl_error('{"keywords": ["cup"], "frame": 1.0}') == "'frame' must be a whole number from 0 to 2**53"
    assert jsonl_error('{"keywords": ["cup"], "time": "NaN"}') == "'time' must be a finite number of seconds >= 0"
    # A user's braces are text, not a template pydantic fills in.
    assert "{a}{b}" in jsonl_error('{"keywords": ["{a}{b}' + "z" * 200 + '"]}')


def test_a_good_line_keeps_what_it_says_and_what_rides_along():
    line = parse_line(
        '{"keywords": {"Cups": 2, "tea": 0}, "task": " drinking ", "frame": 40, "time": 1.6, "source": 3, '
        '"description": 7, "similar_to": "eating"}',
        "f:1",
        need_task=True,
    )
    r = line.record
    assert dict(r.keywords) == {"cup": 2} and r.label == "drinking" and line.zero_counts == ("tea",)
    assert (r.frame_index, r.frame_time, r.source, r.description) == (40, 1.6, "3", None)
    assert line.raw["similar_to"] == "eating"


def test_the_models_share_one_schema_for_the_keywords():
    post, line = Observation.model_json_schema(), ObservationLine.model_json_schema()
    assert post["properties"]["keywords"] == line["properties"]["keywords"]
    shapes = post["properties"]["keywords"]["anyOf"]
    phrases, counts = shapes
    assert (phrases["type"], phrases["minItems"], phrases["maxItems"]) == ("array", 1, MAX_PHRASES)
    assert (counts["type"], counts["maxProperties"]) == ("object", MAX_COUNTED_WORDS)
    assert phrases["items"]["maxLength"] == counts["propertyNames"]["maxLength"] == 200
    assert "task" not in post["properties"] and "task" in line["properties"]
    with pytest.raises(ValidationError) as err:
        Observation.model_validate({"keywords": ["cup"], "clip": "x" * 201})
    assert one_line(err.value) == "'clip' must be a string of at most 200 characters"


def test_serve_takes_counts_as_a_line_does_and_refuses_only_zeros(served):
    kb, server = served
    words = list(known_words(kb))
    counted = httpx.post(f"{server.url}/observations", json={"keywords": {w: 2 for w in words}})
    assert counted.status_code == 200, counted.text
    assert counted.json()["decision"] == "known" and counted.json()["task"] == "walking"
    zeros = httpx.post(f"{server.url}/observations", json={"keywords": {"cup": 0}})
    assert zeros.status_code == 422 and zeros.json() == {"error": "every keyword has count 0; nothing was observed"}
    assert jsonl_error('{"keywords": {"cup": 0}}') == "every keyword has count 0; nothing was observed"
