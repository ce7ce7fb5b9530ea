"""Schemathesis fuzzes every operation of /openapi.json against the real app (no scheduler, its own
database): no request may produce a 5xx, and responses match their documented schemas.

The number of requests sent is printed at the end of the session's report."""

from __future__ import annotations

import os
from collections import Counter

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from service_testing import SUMMARY, settings_env

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]
SENT: Counter[int] = Counter()  # status code -> requests
EXAMPLES = int(os.environ.get("CONDT_FUZZ_EXAMPLES", "50"))  # per operation and mode


@pytest.fixture(scope="module")
def fuzzed_app(tmp_path_factory, stored_hopper):
    from service.app import create_app

    db = tmp_path_factory.mktemp("fuzz") / "service.db"
    with settings_env(CONDT_DATABASE_URL=f"sqlite:///{db}", CONDT_MAX_GRID_SIZE="40"):
        app = create_app(scheduler=False)

        @app.middleware("http")
        async def count(request, call_next):
            response = await call_next(request)
            SENT[response.status_code] += 1
            return response

        yield app


def _fuzz(operation, mode: GenerationMode, examples: int) -> None:
    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck), phases=[Phase.generate])
    def run(case) -> None:
        case.call_and_validate(checks=CHECKS)

    try:
        run()
    except Unsatisfiable:  # negative data for an operation without parameters or body
        assert mode is GenerationMode.NEGATIVE


@pytest.mark.slow(reason="fuzzes every operation of the API, both modes (30 s)")
def test_no_request_makes_the_api_fail(fuzzed_app):
    """Every operation, with schema-valid and schema-violating data (paths, queries, bodies)."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", fuzzed_app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 14
    for operation in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            _fuzz(operation, mode, EXAMPLES)
    total = sum(SENT.values())
    line = (f"schemathesis: {total} requests over {len(operations)} operations; status codes "
            + ", ".join(f"{code}: {n}" for code, n in sorted(SENT.items())))
    SUMMARY.append(line)
    assert not any(code >= 500 for code in SENT), line
