"""Schemathesis fuzzes every route in the daemon's own OpenAPI document: no 5xx, no hang,
every 4xx has a ``detail`` that says something."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from conftest import RunningDaemon, sim_overrides


@pytest.fixture(scope="module")
def fuzz_daemon(tmp_path_factory):
    d = RunningDaemon(sim_overrides(tmp_path_factory.mktemp("fuzz"))).start()
    yield d
    d.stop()


@pytest.fixture(scope="module")
def api_schema(fuzz_daemon):
    schema = schemathesis.openapi.from_url(fuzz_daemon.url + "/openapi.json")
    # an endless MJPEG stream is no request/response route to fuzz
    return schema.exclude(path="/video.mjpg")


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors_and_every_client_error_explains(case, fuzz_daemon):
    response = case.call(timeout=10)
    assert response.status_code < 500, (case.method, case.path, response.status_code, response.text[:300])
    if 400 <= response.status_code < 500:
        body = response.json()
        assert isinstance(body.get("detail"), str) and len(body["detail"]) > 10, body
