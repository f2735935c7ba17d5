"""Property-based run of the OpenAPI spec (schemathesis, ASGI transport): no 500 and no response that breaks
its own schema, over the read-only service and over the token service without credentials."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from hydra_db_service import ServiceSettings, create_app

TOKEN = "schemathesis-token"
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def read_schema(app):
    return schemathesis.openapi.from_asgi("/openapi.json", app)


@pytest.fixture(scope="module")
def token_schema(explored, tmp_path_factory):
    import sqlite3

    target = tmp_path_factory.mktemp("schemathesis_db") / "copy.db"
    src, dst = sqlite3.connect(explored[1]), sqlite3.connect(target)
    src.backup(dst)
    src.close()
    dst.close()
    return schemathesis.openapi.from_asgi("/openapi.json", create_app(ServiceSettings(db_url=f"sqlite:///{target}", token=TOKEN)))


def run_all(schema, check, include_tag=None, headers=None, skip=()) -> int:
    """Every operation of ``schema`` under hypothesis. (schemathesis' lazy fixture loader fails on pytest 9,
    so the operations are iterated here with schemathesis' own strategies.)"""
    from hypothesis import given

    n = 0
    for result in schema.get_all_operations():
        operation = result.ok()
        if include_tag is not None and include_tag not in (operation.tags or []):
            continue
        if (operation.method.upper(), operation.path) in skip:
            continue

        @given(case=operation.as_strategy())
        @SETTINGS
        def one(case):
            check(case, case.call_and_validate(headers=headers))

        one()
        n += 1
    return n


def test_read_api_conforms_to_its_schema(read_schema):
    def check(case, response):
        assert response.status_code < 500

    assert run_all(read_schema, check) >= 12


def test_actions_without_a_token_are_refused_and_documented(token_schema):
    def check(case, response):
        assert response.status_code in (401, 403, 422), (case.path, response.status_code)

    assert run_all(token_schema, check, include_tag="actions") == 4


def test_actions_with_the_token_conform_to_their_schema(token_schema):
    """Pause / resume / enqueue with the right token on a private copy (creating runs is left out: random
    systems would mean random numerical work)."""
    def check(case, response):
        assert response.status_code < 500

    n = run_all(token_schema, check, include_tag="actions", headers={"Authorization": f"Bearer {TOKEN}"},
                skip={("POST", "/runs")})
    assert n == 3
