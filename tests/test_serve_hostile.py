"""`capa serve` against hostile requests (issue 33, part 6): bounded integers, upload names never
used beyond their extension, one error envelope for every status, tokens a client can send, the
bearer scheme in any case, and a shutdown without a traceback."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
import zlib

import httpx
import pytest
from conftest import free_port, trained_kb, write_jsonl
from sqlalchemy import select

from capa.core.errors import InputError
from capa.kb.base import KnowledgeBase
from capa.kb.models import Observation
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.serve.app import create_app
from capa.serve.background import BackgroundServer
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

WORLD = SynthConfig(tasks=3, similar=1, unfamiliar=1, train_per_task=20)
TOKEN = "a-token-of-enough-characters"


@pytest.fixture(scope="module")
def kb(tmp_path_factory):
    where = tmp_path_factory.mktemp("serve")
    handle = KnowledgeBase(f"sqlite:///{where / 'serve.db'}")
    build_from_jsonl(handle, [write_jsonl(where / "train.jsonl", World(WORLD).lines("train"))])
    taskset.ensure(handle, TaskSetConfig(episodes=20))
    yield handle
    handle.close()


@pytest.fixture(scope="module")
def server(kb):
    from test_ingest import stub_config

    running = BackgroundServer(create_app(Service(kb, stub_config), TOKEN))
    yield running
    running.stop()


def _get(server, path: str, **kw):
    return httpx.get(f"{server.url}{path}", headers={"Authorization": f"Bearer {TOKEN}"}, **kw)


def _post(server, path: str, **kw):
    return httpx.post(f"{server.url}{path}", headers={"Authorization": f"Bearer {TOKEN}"}, **kw)


def _png(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b"\x00" * 10))
        + chunk(b"IEND", b"")
    )


def _an_image() -> bytes:
    import cv2
    import numpy as np

    ok, png = cv2.imencode(".png", np.full((60, 80, 3), (30, 160, 200), np.uint8))
    return png.tobytes()


@pytest.mark.parametrize(
    "path",
    [
        "/observations/9223372036854775808/feedback",
        "/observations/-1/feedback",
        "/observations/99999999999999999999999/feedback",
    ],
)
def test_an_observation_number_out_of_range_is_422(server, path):
    r = _post(server, path, json={"task": "drinking"})
    assert r.status_code == 422 and set(r.json()) == {"error"} and "seq" in r.json()["error"]


@pytest.mark.parametrize("query", ["since=9223372036854775808", "limit=0", "since=-2", "limit=10001"])
def test_query_integers_are_bounded(server, query):
    r = _get(server, f"/detections?{query}")
    assert r.status_code == 422 and set(r.json()) == {"error"}


def test_a_task_name_too_long_for_any_task_is_422(server):
    r = _get(server, "/tasks/" + "x" * 300)
    assert r.status_code == 422 and set(r.json()) == {"error"}


@pytest.mark.parametrize(
    "status, request_",
    [
        (404, ("GET", "/no/such/route")),
        (405, ("GET", "/observations")),
        (405, ("DELETE", "/tasks")),
        (400, ("POST", "/observations")),
    ],
)
def test_every_status_answers_the_one_error_envelope(server, status, request_):
    method, path = request_
    kw = {}
    if status == 400:  # a multipart body whose boundary never comes
        kw = {
            "content": b"--nope\r\n",
            "headers": {"content-type": "multipart/form-data; boundary=x", "Authorization": f"Bearer {TOKEN}"},
        }
    else:
        kw = {"headers": {"Authorization": f"Bearer {TOKEN}"}}
    r = httpx.request(method, f"{server.url}{path}", **kw)
    assert r.status_code == status and set(r.json()) == {"error"} and r.json()["error"], r.text


def test_an_upload_named_300_characters_is_taken_and_its_name_kept_out(server, kb):
    name = "a" * 296 + ".png"
    r = _post(server, "/observations", files={"image": (name, _an_image(), "image/png")})
    assert r.status_code == 200, r.text
    with kb.begin() as conn:
        sources = set(conn.execute(select(Observation.source).where(Observation.kind == "adapt")).scalars())
    assert "serve:upload" in sources and not any(name[:50] in (s or "") for s in sources)
    odd = _post(server, "/observations", files={"image": ("../../etc/passwd\u202e.exe", _an_image(), "image/png")})
    assert odd.status_code == 200, odd.text


def test_an_upload_whose_header_claims_65535_squared_pixels_is_422(server):
    r = _post(server, "/observations", files={"image": ("big.png", _png(65535, 65535), "image/png")})
    assert r.status_code == 422 and "not an image" in r.json()["error"]


@pytest.mark.parametrize(
    "header, status",
    [
        (f"Bearer {TOKEN}", 200),
        (f"bearer {TOKEN}", 200),
        (f"BEARER {TOKEN}", 200),
        (f"Bearer   {TOKEN}", 200),
        (f"Basic {TOKEN}", 401),
        (TOKEN, 401),
        (f"Bearer{TOKEN}", 401),
        ("Bearer", 401),
    ],
)
def test_the_bearer_scheme_is_case_insensitive_and_nothing_else_passes(server, header, status):
    r = httpx.get(f"{server.url}/tasks", headers={"Authorization": header})
    assert r.status_code == status and (status == 200 or set(r.json()) == {"error"})


@pytest.mark.parametrize("token", [" " * 16, "\t" * 20, "sixteen chars ok", "short", "tok\x00" * 5])
def test_a_token_no_client_could_send_is_refused(kb, token, cli):
    with pytest.raises(InputError, match="--token"):
        create_app(Service(kb), token)
    result = cli("serve", "--token", token)
    assert result.exit_code == 2 and "--token must be" in result.stderr


def test_a_served_process_stops_without_a_traceback_twice(tmp_path):
    """The lemma memo is read in a worker thread and written at exit by the main thread."""
    db = tmp_path / "s.db"
    trained_kb(db, World(WORLD).lines("train"), episodes=10).close()
    env = {**os.environ, "CAPA_CACHE_DIR": str(tmp_path / "cache")}
    for round_ in range(2):  # the second round reads the memo the first one wrote
        port = free_port()
        proc = subprocess.Popen(
            [sys.executable, "-c", "from capa.cli import main; main()", "--db", str(db), "serve", "--port", str(port)],
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            deadline = time.time() + 60
            while time.time() < deadline:
                try:
                    if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            words = [f"zqx{round_}{i}ings" for i in range(5)] + ["running", "shoes", "walked"]
            r = httpx.post(f"http://127.0.0.1:{port}/observations", json={"keywords": words}, timeout=30)
            assert r.status_code == 200, r.text
        finally:
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=30)
        assert "Traceback" not in stderr and "Error" not in stderr, stderr
    assert (tmp_path / "cache").exists()
