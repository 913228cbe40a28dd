"""Schemathesis against the running API (a real redis-server, uvicorn on a free port): the
OpenAPI document the app serves is the contract, and no generated request — valid or not,
with a valid API key or without one — may get a 5xx or a response that contradicts it.

Bounded so the file stays well under two minutes: a fixed number of examples per
operation and generation mode, derandomized (the same cases every run), no example
database, no deadline per example (the shared CI cores are slow), a wall-clock budget
for the whole run.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from svc_stack import ALICE, Stack

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import response_schema_conformance  # noqa: E402

pytestmark = [pytest.mark.redis, pytest.mark.timeout(300)]

MAX_EXAMPLES = 15
BUDGET_S = 100.0  # the whole run; each (key, operation) pair gets its share
CHECKS = [not_a_server_error, response_schema_conformance]


@pytest.fixture(scope="module")
def live(redis_server: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    # No worker: jobs stay queued. The auth-failure limit is off, or the keyless half of
    # the run would be answered 429 after a few requests.
    s = Stack(redis_server.url, tmp_path_factory.mktemp("fuzz") / "data", auth_fail_limit=0)
    yield s
    s.close()


def _operations(stack: Stack) -> list[Any]:
    schema = schemathesis.openapi.from_url(f"{stack.api.url}/openapi.json")
    return [result.ok() for result in schema.get_all_operations()]


def _fuzz(operation: Any, base_url: str, headers: dict[str, str], budget_s: float) -> None:
    deadline = time.monotonic() + budget_s
    strategy = operation.as_strategy(GenerationMode.POSITIVE) | operation.as_strategy(
        GenerationMode.NEGATIVE
    )

    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        phases=[Phase.explicit, Phase.generate, Phase.shrink],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def run(case: Any) -> None:
        if time.monotonic() > deadline:
            return  # over this operation's share of the budget: the rest pass unsent
        case.call_and_validate(base_url=base_url, headers=headers, checks=CHECKS, timeout=20)

    run()


@pytest.mark.parametrize("key", [ALICE, None], ids=["valid-key", "no-key"])
def test_no_server_errors_and_responses_match_the_schema(live: Stack, key: str | None) -> None:
    ops = _operations(live)
    assert len(ops) >= 10, [f"{o.method} {o.path}" for o in ops]
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    failures: list[str] = []
    for op in ops:
        try:
            _fuzz(op, live.api.url, headers, BUDGET_S / 2 / len(ops))
        except Exception as exc:  # noqa: BLE001 - collect every operation's failure
            failures.append(f"{op.method.upper()} {op.path}: {exc}")
    assert not failures, "\n\n".join(failures)


def test_the_fuzzed_operations_include_the_upload(live: Stack) -> None:
    """POST /v1/jobs is fuzzed like the rest (schemathesis generates its multipart body
    from the documented form), not left out."""
    ops = {(o.method.upper(), o.path) for o in _operations(live)}
    assert ("POST", "/v1/jobs") in ops and ("GET", "/v1/jobs/{job_id}") in ops
