"""The dashboard (`GET /`) and its event stream (`GET /events`): over HTTP, and in a real
headless Chromium driving the page against a real `capa serve` on 127.0.0.1."""

import json
import threading
from pathlib import Path

import httpx
import pytest
from browser import Browser
from conftest import free_port, trained_kb, write_jsonl

from capa.kb.base import KnowledgeBase
from capa.kb.records import keyword_counts
from capa.serve.app import create_app
from capa.serve.background import BackgroundServer
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

pytestmark = pytest.mark.slow  # a real browser against a real server: `-m "not slow"` leaves them out

WORLD = SynthConfig(tasks=4, similar=2, unfamiliar=2, train_per_task=40)
HOSTILE = "<script>window.pwned = 1</script> & <b>bold</b>"  # a task name is user data
TOKEN = "dashboard-token-for-the-tests"
DOCS = Path(__file__).resolve().parent.parent / "docs"


@pytest.fixture
def kb(tmp_path):
    lines = list(World(WORLD).lines("train")) + [{"task": HOSTILE, "keywords": ["quux", "zorble", "frob"]}] * 6
    handle = trained_kb(tmp_path / "dash.db", lines, episodes=20)
    yield handle
    handle.close()


def frames(n=6):
    return [list(x["keywords"]) for x in World(WORLD).lines("stream", sample_seed=4)][:n]


def read_events(url, want, got, headers=None):
    with httpx.stream("GET", url, timeout=20, headers=headers or {}) as stream:
        kind = None
        for line in stream.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                got.append((kind, json.loads(line[6:])))
                if len(got) >= want:
                    return


def test_events_stream_each_committed_detection_and_catch_up_from_the_store(kb):
    server = BackgroundServer(create_app(Service(kb)))
    try:
        first = httpx.post(f"{server.url}/observations", json={"keywords": frames()[0]}).json()
        got: list = []
        follower = threading.Thread(target=read_events, args=(f"{server.url}/events", 3, got))
        follower.start()
        for f in frames()[1:3]:
            httpx.post(f"{server.url}/observations", json={"keywords": f})
        follower.join(20)
        assert [d["seq"] for _, d in got] == [0, 1, 2] and got[0][1]["decision"] == first["decision"]
        # A follower that says where it was (EventSource's Last-Event-ID) is sent only what came after.
        again: list = []
        read_events(f"{server.url}/events", 1, again, headers={"Last-Event-ID": "1"})
        assert [d["seq"] for _, d in again] == [2]
    finally:
        server.stop()


def test_the_page_and_events_need_the_token_and_a_login_sets_it(kb):
    server = BackgroundServer(create_app(Service(kb), token=TOKEN))
    try:
        page = httpx.get(f"{server.url}/")
        assert page.status_code == 401 and "<form" in page.text and "EventSource" not in page.text
        assert httpx.get(f"{server.url}/events").status_code == 401
        wrong = httpx.post(f"{server.url}/login", data={"token": "nope"})
        assert wrong.status_code == 401 and "not this server's" in wrong.text
        with httpx.Client(base_url=server.url) as client:
            done = client.post("/login", data={"token": TOKEN})
            assert done.status_code == 303 and "httponly" in done.headers["set-cookie"].lower()
            assert client.get("/").status_code == 200 and "EventSource" in client.get("/").text
            assert client.get("/tasks").status_code == 200  # the cookie opens the API the page reads
    finally:
        server.stop()


browser_binary = Browser.find()
needs_browser = pytest.mark.skipif(browser_binary is None, reason="no Chromium here (.ci/run installs Debian's)")


@needs_browser
def test_in_a_real_browser_the_page_shows_the_tasks_a_new_detection_and_names_as_text(kb):
    server = BackgroundServer(create_app(Service(kb)))
    assert browser_binary is not None
    browser = Browser(browser_binary, free_port())
    try:
        browser.open(f"{server.url}/")
        names = browser.wait_for(
            "document.querySelectorAll('#tasks tbody tr').length >= 5 && "
            "[...document.querySelectorAll('#tasks tbody tr td:first-child')].map(td => td.textContent)"
        )
        assert HOSTILE in names  # shown as the text it is ...
        assert browser.js(
            "window.pwned === undefined && document.querySelectorAll('#tasks b').length === 0"
        )  # ... not run
        browser.wait_for("document.getElementById('status').textContent === 'live'")
        posted = httpx.post(f"{server.url}/observations", json={"keywords": frames()[0]}).json()
        shown = browser.wait_for(
            "(() => { const r = [...document.querySelectorAll('#timeline tbody tr')].map(tr => "
            "[...tr.children].map(td => td.textContent)); "
            f"return r.length > 0 && r[0][0] === {json.dumps(str(posted['seq']))} && r; }})()",
            timeout=10.0,
        )
        assert shown[0][0] == str(posted["seq"]) and shown[0][1] == posted["decision"]
        browser.screenshot(DOCS / "dashboard.png")
    finally:
        browser.close()
        server.stop()


def test_capa_dashboard_reads_a_kb_without_a_policy_and_refuses_writes(tmp_path):
    plain = KnowledgeBase(f"sqlite:///{tmp_path / 'plain.db'}")
    build_from_jsonl(plain, [write_jsonl(tmp_path / "t.jsonl", World(WORLD).lines("train"))])  # no policy
    server = BackgroundServer(create_app(Service(plain, read_only=True)))
    try:
        assert httpx.get(f"{server.url}/").status_code == 200
        assert {t["task"] for t in httpx.get(f"{server.url}/tasks").json()} == {t.name for t in World(WORLD).known}
        assert httpx.get(f"{server.url}/detections").json() == []
        refused = httpx.post(f"{server.url}/observations", json={"keywords": ["cup"]})
        assert refused.status_code == 409 and "capa serve" in refused.json()["error"]
    finally:
        server.stop()
        plain.close()


def test_the_dashboard_follows_what_another_process_serves_on_the_same_kb(kb):
    from capa.adapt.session import ServeSession

    writer = ServeSession(kb)  # `capa serve` elsewhere: its events are not this process's
    writer.observe(keyword_counts(frames()[0]))
    server = BackgroundServer(create_app(Service(kb, read_only=True)))
    try:
        got: list = []
        follower = threading.Thread(target=read_events, args=(f"{server.url}/events", 3, got))
        follower.start()
        for f in frames()[1:3]:
            writer.observe(keyword_counts(f))
        follower.join(20)
        assert [d["seq"] for _, d in got] == [0, 1, 2]  # the first from the store, then read as they come
    finally:
        server.stop()


def test_the_experiment_pages_show_abatest_runs_and_their_curves(cli, db_url):
    from sqlalchemy import inspect

    assert (
        cli("abatest", "--learner", "q", "--trials", "2", "--max-epochs", "10", "--success-window", "5").exit_code == 0
    )
    kb = KnowledgeBase(db_url)
    server = BackgroundServer(create_app(Service(kb, read_only=True)))
    try:
        (listed,) = httpx.get(f"{server.url}/runs").json()
        assert listed["learner"] == "q" and listed["status"] == "done"
        one = httpx.get(f"{server.url}/runs/{listed['id']}").json()
        assert [p["phase"] for p in one["phases"]] == ["A1", "B", "A2"] and one["phases"][0]["trials"] == 2
        png = httpx.get(f"{server.url}/runs/{listed['id']}/plot.png")
        assert png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
        gone = httpx.get(f"{server.url}/runs/99")
        assert gone.status_code == 404 and "no abatest run 99" in gone.json()["error"]
        assert httpx.get(f"{server.url}/studies").json() == []
        assert not inspect(kb.engine).has_table("studies")  # reading made no Optuna tables
        if browser_binary is not None:  # the page lists the run and draws it on a click
            browser = Browser(browser_binary, free_port())
            try:
                browser.open(f"{server.url}/")
                browser.wait_for("document.querySelectorAll('#runs tbody tr').length === 1")
                browser.js("document.querySelector('#runs tbody tr').click()")
                browser.wait_for(
                    "(() => { const i = document.querySelector('#run img'); "
                    "return i && i.complete && i.naturalWidth > 0; })()"
                )
                browser.screenshot(DOCS / "dashboard-experiments.png")
            finally:
                browser.close()
    finally:
        server.stop()
        kb.close()


def test_a_tune_study_is_listed_and_shown_with_every_setting(cli, db_url):
    assert (
        cli(
            "tune",
            "--learner",
            "pg",
            "--table1",
            "--settings",
            "2",
            "--trials",
            "2",
            "--max-epochs",
            "10",
            "--success-window",
            "5",
            "--every",
            "5",
        ).exit_code
        == 0
    )
    kb = KnowledgeBase(db_url)
    server = BackgroundServer(create_app(Service(kb, read_only=True)))
    try:
        (listed,) = httpx.get(f"{server.url}/studies").json()
        shown = httpx.get(f"{server.url}/studies/{listed['study']}").json()
        assert listed["learner"] == "pg" and len(shown["settings_tried"]) == 2
        assert {t["state"] for t in shown["settings_tried"]} <= {"complete", "pruned", "fail"}
        gone = httpx.get(f"{server.url}/studies/nope")
        assert gone.status_code == 404 and "nope" in gone.json()["error"]
    finally:
        server.stop()
        kb.close()


def _stream(n=40):
    return list(World(WORLD).lines("stream", sample_seed=4))[:n]


@needs_browser
def test_the_page_shows_novelty_events_and_both_accuracies_as_labels_come_in(kb):
    """A detection that makes a task is a novelty event; feedback that merges or renames it is
    another; the header counts adaptation and detection accuracy over the labelled ones."""
    server = BackgroundServer(create_app(Service(kb)))
    assert browser_binary is not None
    browser = Browser(browser_binary, free_port())
    try:
        browser.open(f"{server.url}/")
        browser.wait_for("document.getElementById('status').textContent === 'live'")
        made = None
        for line in _stream():
            answer = httpx.post(f"{server.url}/observations", json={"keywords": list(line["keywords"])}).json()
            if answer["new_task"]:
                made = (answer, line)
                break
        assert made is not None, "no observation of the stream made a task"
        answer, line = made
        said = f"#{answer['seq']}: made {answer['new_task']}"
        # The list shows a placeholder until the event arrives: wait for the event itself.
        events = browser.wait_for(
            "(() => { const e = [...document.querySelectorAll('#novelty li')].map(li => li.textContent); "
            f"return e.some(t => t.includes({json.dumps(said)})) && e; }})()",
            timeout=10.0,
        )
        assert any(said in e for e in events), events
        made_row = browser.wait_for(
            "[...document.querySelectorAll('#tasks tbody tr')].map(tr => [...tr.children].map(td => td.textContent))"
            f".find(r => r[0] === {json.dumps(answer['new_task'])})",
            timeout=20.0,  # the task list is read again once an observation made a task
        )
        assert made_row[-1][:2] == "20" and made_row[1] != "isolated"  # when it was made, and from what
        told = httpx.post(f"{server.url}/observations/{answer['seq']}/feedback", json={"task": line["task"]}).json()
        header = browser.wait_for(
            "(() => { const t = document.getElementById('accuracy').textContent; "
            "return t.includes('detection') && t; })()",
            timeout=10.0,
        )
        assert "of 1 labelled" in header
        shown_detection = 100.0 if told["detection_correct"] else 0.0
        assert f"detection {shown_detection:.1f} %" in header
        (stored,) = [d for d in httpx.get(f"{server.url}/detections").json() if d["seq"] == answer["seq"]]
        assert stored["truth"] == told["truth"] and stored["detection_correct"] == told["detection_correct"]
        if told["new_task"] != answer["new_task"]:  # merged back, or renamed to the label
            events = browser.wait_for(
                "(() => { const e = [...document.querySelectorAll('#novelty li')].map(li => li.textContent); "
                "return e.length >= 2 && e; })()",
                timeout=10.0,
            )
            said = "merged into" if told["new_task"] is None else "renamed"
            assert said in events[0] and answer["new_task"] in events[0], events
    finally:
        browser.close()
        server.stop()


def test_a_capa_runs_page_lists_its_decisions_with_explanations_and_draws_them(cli, db_url):
    args = ["abatest", "--learner", "capa", "--trials", "2", "--max-epochs", "30", "--success-window", "5"]
    assert cli(*args, "--set", "warmup=300", "--set", "calibration=300").exit_code == 0
    kb = KnowledgeBase(db_url)
    server = BackgroundServer(create_app(Service(kb, read_only=True)))
    try:
        (listed,) = httpx.get(f"{server.url}/runs").json()
        one = httpx.get(f"{server.url}/runs/{listed['id']}").json()
        assert [n["switch"] for n in one["novelty"]] == ["A1->B", "B->A2"]
        decided = one["decisions"]
        assert one["decisions_total"] == len(decided) > 0
        assert {d["phase"] for d in decided} <= {"A1", "B", "A2"} and all(d["epoch"] >= 0 for d in decided)
        remaps = [d for d in decided if d["decision"] == "remap" and d["phase"] == "B"]
        assert remaps and all("actions relabelled [1, 0]" in d["explanation"] for d in remaps)
        png = httpx.get(f"{server.url}/runs/{listed['id']}/plot.png")
        assert png.content[:4] == b"\x89PNG"
        if browser_binary is not None:
            browser = Browser(browser_binary, free_port())
            try:
                browser.open(f"{server.url}/")
                browser.wait_for("document.querySelectorAll('#runs tbody tr').length === 1")
                browser.js("document.querySelector('#runs tbody tr').click()")
                rows = browser.wait_for(
                    "(() => { const r = document.querySelectorAll('#decisions tr'); "
                    "return r.length > 1 && [...r].map(tr => tr.textContent); })()"
                )
                assert len(rows) == len(decided) + 1 and any("actions relabelled" in r for r in rows)
            finally:
                browser.close()
    finally:
        server.stop()
        kb.close()
