"""`capa serve` against a real uvicorn server on 127.0.0.1, spoken to with httpx."""

from concurrent.futures import ThreadPoolExecutor
from unittest.mock import ANY

import cv2
import httpx
import numpy as np
import pytest
from conftest import write_jsonl

from capa.kb.base import KnowledgeBase
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.serve.app import create_app
from capa.serve.background import BackgroundServer
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

WORLD = SynthConfig(tasks=4, similar=2, unfamiliar=2, train_per_task=40)
TOKEN = "s3cret-token-for-the-tests"


@pytest.fixture
def kb(tmp_path):
    handle = KnowledgeBase(f"sqlite:///{tmp_path / 'serve.db'}")
    build_from_jsonl(handle, [write_jsonl(tmp_path / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(handle, TaskSetConfig(episodes=50))
    yield handle
    handle.close()


def _server(kb, token=None, perception=None):
    return BackgroundServer(create_app(Service(kb, perception), token))


@pytest.fixture
def server(kb):
    running = _server(kb)
    yield running
    running.stop()


def known_words(kb, task="walking", n=8):
    world = World(WORLD)
    return next(t for t in world.known if t.name == task).words[:n]


def test_an_observation_gets_a_decision_a_sentence_and_an_id(server, kb):
    words = list(known_words(kb))
    r = httpx.post(f"{server.url}/observations", json={"keywords": words})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["decision"] == "known" and body["task"] == "walking" and body["response"]
    assert body["seq"] == 0 and body["observation_id"] > 0 and 0 < body["similarity"] <= 1
    again = httpx.post(f"{server.url}/observations", json={"keywords": words}).json()
    assert again["seq"] == 1 and again["observation_id"] == body["observation_id"]  # the same content, one row
    listed = httpx.get(f"{server.url}/detections", params={"since": 0}).json()
    assert [d["seq"] for d in listed] == [1]
    health = httpx.get(f"{server.url}/health").json()
    assert health["status"] == "ok" and health["tasks"] == 4 and health["observations"] == 2


def test_feedback_later_is_the_online_update(server):
    world = World(WORLD)
    similar = next(t for t in world.novel if t.kind == "similar")
    words = list(similar.words[-10:])  # mostly its own words: novel, near its parent
    body = httpx.post(f"{server.url}/observations", json={"keywords": words}).json()
    assert body["decision"] in ("similar", "unfamiliar")
    fed = httpx.post(f"{server.url}/observations/{body['seq']}/feedback", json={"task": similar.name})
    assert fed.status_code == 200, fed.text
    assert fed.json()["label"] == similar.name
    tasks = {t["task"]: t for t in httpx.get(f"{server.url}/tasks").json()}
    if body["decision"] == "similar":  # the label names a task the AKB lacked: it exists now
        assert tasks[similar.name]["origin"] == "transfer"
    twice = httpx.post(f"{server.url}/observations/{body['seq']}/feedback", json={"task": similar.name})
    assert twice.status_code == 409 and "had its feedback" in twice.json()["error"]
    missing = httpx.post(f"{server.url}/observations/999/feedback", json={"task": "walking"})
    assert missing.status_code == 404 and "no observation 999" in missing.json()["error"]


def test_tasks_and_one_task(server):
    tasks = httpx.get(f"{server.url}/tasks").json()
    assert {t["task"] for t in tasks} == {t.name for t in World(WORLD).known}
    one = httpx.get(f"{server.url}/tasks/walking", params={"top": 3}).json()
    assert len(one["top_keywords"]) == 3 and one["total"] > 0
    assert httpx.get(f"{server.url}/tasks/nope").status_code == 404


@pytest.mark.parametrize(
    "body, fragment",
    [
        ({"keywords": []}, "at least 1"),
        ({"keywords": ["the", "a"]}, "no keywords left"),
        ({"words": ["cup"]}, "keywords"),
        ({"keywords": "cup"}, "keywords"),
    ],
)
def test_bad_requests_are_one_json_error_line(server, body, fragment):
    r = httpx.post(f"{server.url}/observations", json=body)
    assert r.status_code == 422 and fragment in r.json()["error"], r.text
    assert "Traceback" not in r.text


def test_an_upload_that_is_not_an_image_is_refused_and_an_image_is_seen(kb, tmp_path):
    from test_ingest import stub_config

    running = _server(kb, perception=stub_config)
    try:
        r = httpx.post(f"{running.url}/observations", files={"image": ("x.jpg", b"not an image", "image/jpeg")})
        assert r.status_code == 422 and "not an image" in r.json()["error"]
        empty = httpx.post(f"{running.url}/observations", files={"image": ("x.png", b"", "image/png")})
        assert empty.status_code == 422
        image = np.zeros((120, 160, 3), np.uint8)
        image[:] = (30, 160, 200)
        ok, png = cv2.imencode(".png", image)
        seen = httpx.post(
            f"{running.url}/observations", files={"image": ("f.png", png.tobytes(), "image/png")}, data={"clip": "cam0"}
        )
        assert seen.status_code == 200, seen.text
        assert seen.json()["keywords"] and seen.json()["clip"]["id"] == "cam0"
        garbage = httpx.post(
            f"{running.url}/observations", content=b"\xff\xfe", headers={"content-type": "application/json"}
        )
        assert garbage.status_code == 422
    finally:
        running.stop()


def test_a_clip_combines_its_frames(server):
    words = list(known_words(None, "walking", 12))
    rng = np.random.default_rng(0)
    last = None
    for _ in range(4):
        frame = [str(w) for w in rng.choice(words, 4, replace=False)]
        last = httpx.post(f"{server.url}/observations", json={"keywords": frame, "clip": "hall"}).json()
    assert last["clip"]["frames"] == 4 and last["clip"]["task"] == "walking"


def test_the_token_is_checked_on_every_request(kb):
    running = _server(kb, token=TOKEN)
    try:
        words = list(known_words(kb))
        assert httpx.post(f"{running.url}/observations", json={"keywords": words}).status_code == 401
        wrong = httpx.get(f"{running.url}/tasks", headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401 and TOKEN not in wrong.text
        right = httpx.post(
            f"{running.url}/observations", json={"keywords": words}, headers={"Authorization": f"Bearer {TOKEN}"}
        )
        assert right.status_code == 200
        assert httpx.get(f"{running.url}/health").status_code == 200  # liveness needs none
    finally:
        running.stop()


def test_concurrent_requests_lose_no_update(server, kb):
    world = World(WORLD)
    frames = [list(ln["keywords"]) for ln in world.lines("stream", sample_seed=3)][:40]
    with httpx.Client() as client, ThreadPoolExecutor(8) as pool:
        bodies = list(
            pool.map(lambda f: client.post(f"{server.url}/observations", json={"keywords": f}).json(), frames)
        )
    assert sorted(b["seq"] for b in bodies) == list(range(40))
    listed = httpx.get(f"{server.url}/detections", params={"since": -1}).json()
    assert len(listed) == 40


def test_a_restarted_server_continues_its_run(kb):
    first = _server(kb)
    try:
        httpx.post(f"{first.url}/observations", json={"keywords": list(known_words(kb))})
    finally:
        first.stop()
    second = _server(kb)
    try:
        body = httpx.post(f"{second.url}/observations", json={"keywords": list(known_words(kb, "cleaning"))}).json()
        assert body["seq"] == 1
    finally:
        second.stop()


def test_serving_off_loopback_needs_a_token(cli):
    result = cli("serve", "--host", "0.0.0.0")
    assert result.exit_code == 2 and "give --token" in result.output
    short = cli("serve", "--token", "abc")
    assert short.exit_code == 2 and "at least 16" in short.output


def test_a_body_over_the_bound_is_refused_before_it_is_read(kb):
    """A 200 MB keyword string was once read whole for ten minutes (issue 32)."""
    running = BackgroundServer(create_app(Service(kb), json_bytes=64 * 1024))
    try:
        big = b'{"keywords": ["' + b"x" * 200_000 + b'"]}'
        declared = httpx.post(f"{running.url}/observations", content=big, headers={"content-type": "application/json"})
        assert declared.status_code == 413 and "larger than 0.0625 MiB" in declared.json()["error"]

        def chunks():  # no length given: counted as it arrives
            yield b'{"keywords": ["'
            for _ in range(50):
                yield b"y" * 10_000
            yield b'"]}'

        streamed = httpx.post(
            f"{running.url}/observations", content=chunks(), headers={"content-type": "application/json"}
        )
        assert streamed.status_code == 413
        long = httpx.post(f"{running.url}/observations", json={"keywords": ["z" * 201]})
        many = httpx.post(f"{running.url}/observations", json={"keywords": ["cup"] * 1001})
        assert long.status_code == 422 and "200 characters" in long.json()["error"]
        assert many.status_code == 422 and "1000 items" in many.json()["error"]
        assert httpx.get(f"{running.url}/health").json()["observations"] == 0  # nothing of them stored
        ok = httpx.post(f"{running.url}/observations", json={"keywords": list(known_words(kb))})
        assert ok.status_code == 200
    finally:
        running.stop()


def test_the_api_map_is_behind_the_token_and_documents_every_status(kb):
    running = _server(kb, token=TOKEN)
    public = BackgroundServer(create_app(Service(kb), TOKEN, public_docs=True))
    try:
        for path in ("/docs", "/openapi.json"):
            assert httpx.get(f"{running.url}{path}").status_code == 401
            assert httpx.get(f"{running.url}{path}", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
            assert httpx.get(f"{public.url}{path}").status_code == 200
        spec = httpx.get(f"{public.url}/openapi.json").json()
        observe = spec["paths"]["/observations"]["post"]["responses"]
        assert {"200", "401", "409", "413", "422", "500"} <= set(observe)
        assert {"404"} <= set(spec["paths"]["/observations/{seq}/feedback"]["post"]["responses"])
        assert spec["components"]["schemas"]["Error"]["required"] == ["error"]

        def answer(path: str, method: str = "get") -> dict:
            return spec["paths"][path][method]["responses"]["200"]["content"]["application/json"]["schema"]

        # The answers' schemas come from the response models, not from hand-written entries.
        assert answer("/observations", "post") == {"$ref": "#/components/schemas/Decision"}
        assert answer("/tasks") == {
            "type": "array",
            "items": {"$ref": "#/components/schemas/TaskSummary"},
            "title": ANY,
        }
        assert answer("/detections")["items"] == {"$ref": "#/components/schemas/Detection"}
        assert answer("/tasks/{name}") == {"$ref": "#/components/schemas/TaskDetail"}
        decision = spec["components"]["schemas"]["Decision"]
        assert {"seq", "decision", "task", "similarity", "response"} <= set(decision["required"])
        # ... and every answer is checked against them: what /health says is exactly its model's fields.
        assert set(httpx.get(f"{public.url}/health").json()) == {"status", "kb_revision", "tasks", "observations"}
    finally:
        running.stop()
        public.stop()
