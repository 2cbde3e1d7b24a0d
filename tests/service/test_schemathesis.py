"""Property-based fuzzing of the live service from its own OpenAPI schema: no input gives a 5xx.

Each operation of ``/openapi.json`` gets a bounded number of schemathesis-generated requests
(valid and schema-violating) against a real uvicorn server. The strategies are driven by hypothesis
directly: schemathesis' lazy pytest fixture loader does not run under pytest 9.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from prometheus_client.parser import text_string_to_metric_families
from schemathesis.checks import not_a_server_error

from service.settings import Settings

MAX_EXAMPLES = 25


@pytest.fixture(scope="module")
def fuzz_server(exported) -> Iterator[object]:
    from service.app import create_app
    from service.testing import LiveServer

    live = LiveServer(
        create_app(Settings(model_path=exported["onnx"], threads=1, max_items=4, max_wait_ms=0))
    )
    yield live.start()
    live.stop()


def test_no_server_error_on_any_operation(fuzz_server) -> None:
    schema = schemathesis.openapi.from_url(fuzz_server.url + "/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    paths = {op.path for op in operations}
    assert {"/predict_dims", "/v1/predict_dims", "/healthz", "/readyz", "/v1/model", "/metrics"} <= paths
    assert {"/v2", "/v2/health/ready", "/v2/models/{name}", "/v2/models/{name}/infer"} <= paths
    for operation in operations:

        @settings(
            max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None
        )
        @given(case=operation.as_strategy())
        def fuzz(case: schemathesis.Case) -> None:
            case.call_and_validate(base_url=fuzz_server.url, checks=[not_a_server_error], timeout=30)

        fuzz()
    # The server's own books agree: many requests per route, none answered with a 5xx.
    metrics = httpx.get(fuzz_server.url + "/metrics").text
    counts: dict[tuple[str, str], float] = {}
    for family in text_string_to_metric_families(metrics):  # route labels hold braces: /v2/models/{name}
        for sample in family.samples:
            if sample.name == "lsp_http_requests_total":
                key = (sample.labels["route"], sample.labels["status"])
                counts[key] = counts.get(key, 0.0) + sample.value
    assert not [k for k in counts if k[1].startswith("5")], counts
    for route in ("/predict_dims", "/v2/models/{name}/infer"):
        assert sum(v for (r, _), v in counts.items() if r == route) >= MAX_EXAMPLES // 2, counts
