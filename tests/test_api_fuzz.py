"""Schemathesis fuzzes every route in the daemon's own OpenAPI document: no 5xx, no hang,
every 4xx has a ``detail`` that says something.

(Schemathesis' own pytest plugin does not load under this pytest version, so the
test drives its Hypothesis strategies directly, one operation at a time.)
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from conftest import RunningDaemon, sim_overrides

EXAMPLES_PER_ROUTE = 25


@pytest.fixture(scope="module")
def fuzz_daemon(tmp_path_factory):
    d = RunningDaemon(sim_overrides(tmp_path_factory.mktemp("fuzz"))).start()
    yield d
    d.stop()


def test_no_server_errors_and_every_client_error_explains(fuzz_daemon):
    schema = schemathesis.openapi.from_url(fuzz_daemon.url + "/openapi.json")
    schema = schema.exclude(path="/video.mjpg")  # an endless stream, not a request/response route
    checked = []
    for result in schema.get_all_operations():
        op = result.ok()

        @given(case=op.as_strategy())
        @settings(max_examples=EXAMPLES_PER_ROUTE, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def one(case):
            response = case.call(base_url=fuzz_daemon.url, timeout=10)
            # content, not text: a 200 may be binary (the map PNG)
            where = (case.method, case.formatted_path, case.query, response.status_code, response.content[:300])
            assert response.status_code < 500, where
            if 400 <= response.status_code < 500:
                ctype = response.headers.get("content-type") or [""]  # schemathesis keeps header values as lists
                assert (ctype[0] if isinstance(ctype, list) else ctype).startswith("application/json"), (where, response.headers)
                body = response.json()
                assert isinstance(body.get("detail"), str) and len(body["detail"]) > 10, where

        one()
        checked.append(f"{op.method.upper()} {op.path}")
    print("fuzzed", checked)
    assert "POST /api/cmd_vel" in checked and "GET /api/state" in checked
    assert fuzz_daemon.client().get("/api/health").status_code == 200  # still answering afterwards
