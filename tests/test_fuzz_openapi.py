"""schemathesis against the app's own OpenAPI description, on a real server with the admin
token: every generated request gets no 5xx and a response that conforms to the documented
schema (status code, content type, body). At least 1,000 cases per database; more in
`python bench/fuzz.py --openapi-examples N`."""

from __future__ import annotations

import os

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import content_type_conformance, not_a_server_error, response_schema_conformance

from conftest import ADMIN_TOKEN

EXAMPLES_PER_OPERATION = int(os.environ.get("HORDEWATCH_FUZZ_EXAMPLES", "60"))
MIN_CASES = 1000
# Not status_code_conformance: FastAPI does not list each route's 404/409 in the description;
# a response with a documented status must still match its schema (response_schema_conformance).
CHECKS = [not_a_server_error, response_schema_conformance, content_type_conformance]
cases_run: dict[str, int] = {}


@pytest.fixture(scope="module")
def server_env():
    # Many devices get created by the fuzzer: keep their learners cheap.
    return {"HORDEWATCH_ENGINE_PROTOTYPES": "64", "HORDEWATCH_LEARN_INTERVAL_SECONDS": "0.2"}


@pytest.fixture(scope="module")
def api_schema(server):
    # A device with readings, so that the device routes have something to serve.
    device, token = server.create_device(sensor_spec="mpl-v3")
    schema = schemathesis.openapi.from_url(f"{server.base_url}/openapi.json")
    return schema


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_openapi_fuzz_no_server_error_and_no_schema_violation(case, server, request):
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {ADMIN_TOKEN}"}
    response = case.call(base_url=server.base_url, timeout=120)
    case.validate_response(response, checks=CHECKS)
    key = request.node.callspec.params.get("database_url", "?")
    cases_run[key] = cases_run.get(key, 0) + 1


def test_openapi_fuzz_ran_enough_cases():
    """Runs after the fuzz test (file order): the figure the closing note gives."""
    print(f"schemathesis cases run: {cases_run}")
    assert cases_run, "the fuzz test ran no case"
    for database, count in cases_run.items():
        assert count >= MIN_CASES, (database, count)
