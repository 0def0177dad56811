"""`capa serve` against its own OpenAPI document, by schemathesis (issue 32, part 7): generated
requests for every route, every check schemathesis has - no server error, every status and body
as documented, authentication not ignored, bad data refused, a missing resource answered 404."""

from __future__ import annotations

import pytest
import schemathesis
from conftest import write_jsonl
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import CHECKS
from schemathesis.specs.openapi import checks as openapi_checks

from capa.kb.base import KnowledgeBase
from capa.rl.taskset import training as taskset
from capa.rl.taskset.policy import TaskSetConfig
from capa.serve.app import create_app
from capa.serve.service import Service
from capa.services.build import build_from_jsonl
from capa.synth.world import SynthConfig, World

pytestmark = pytest.mark.slow  # every route fuzzed against its schema: `-m "not slow"` leaves it out

TOKEN = "schemathesis-token-0123456789"
# One check is left out, for a reason JSON Schema cannot state: a request can be schema-valid and
# still mean nothing - keywords that are all stop words or punctuation, a task name holding a
# control character - and the API answers those 422 by design ("schema-valid request rejected").
LEFT_OUT = [openapi_checks.positive_data_acceptance]


def test_every_route_answers_as_its_openapi_document_says(tmp_path):
    kb = KnowledgeBase(f"sqlite:///{tmp_path / 'kb.db'}")
    world = World(SynthConfig(tasks=3, similar=1, unfamiliar=1, train_per_task=10))
    build_from_jsonl(kb, [write_jsonl(tmp_path / "train.jsonl", world.lines("train"))])
    taskset.ensure(kb, TaskSetConfig(episodes=10))
    app = create_app(Service(kb), TOKEN)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, headers={"Authorization": f"Bearer {TOKEN}"})
    every = [check for check in CHECKS.get_all() if check not in LEFT_OUT]
    assert len(every) >= 8  # schemathesis' checks, not a few picked by hand
    failures, operations = [], 0
    # GET /events is a stream that stays open (server-sent events): an example would never end.
    # tests/test_dashboard.py reads it, with and without the token.
    cases = [
        (result.ok(), mode)
        for result in schema.get_all_operations()
        if result.ok().path != "/events"
        for mode in (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE)
    ]
    for operation, mode in cases:
        operations += mode is schemathesis.GenerationMode.POSITIVE

        @given(operation.as_strategy(mode))
        @settings(
            max_examples=25, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
        )
        def check(case):
            case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, checks=every)

        try:
            check()
        except Unsatisfiable:  # a route with no parameters and no body: no negative data to make
            assert mode is schemathesis.GenerationMode.NEGATIVE
        except BaseException as err:  # noqa: BLE001 - every operation is tried, then all failures shown
            if isinstance(err, KeyboardInterrupt):
                raise
            failures.append(f"{operation.label} ({mode.value} data): {str(err)[:800]}")
    kb.close()
    assert operations >= 6
    assert not failures, "\n\n".join(failures)
