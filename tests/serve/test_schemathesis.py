"""Property-based requests from the service's own OpenAPI schema: no input yields a 5xx, and
every response (errors included) has a status code and a body that the schema documents."""

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    positive_data_acceptance,
    response_schema_conformance,
    status_code_conformance,
)

from uaq_monitor.serve import Settings, create_app  # noqa: E402

app = create_app(Settings(fallback_action=0, on_ood="fallback", max_batch=64))
schema = schemathesis.openapi.from_asgi("/openapi.json", app)


@schema.parametrize()
@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case):
    case.call_and_validate(
        checks=[
            not_a_server_error,
            positive_data_acceptance,
            status_code_conformance,
            content_type_conformance,
            response_schema_conformance,
        ]
    )
