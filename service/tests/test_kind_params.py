"""Every kind's params are strict: no coercion that would hide a client's mistake (KindParams)."""

from __future__ import annotations

import types
import typing
from importlib import import_module

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from service.app import create_app
from service.kinds import KIND_MODULES, TEST_KIND_MODULES, KindParams
from service.kinds.order_sweep import OrderSweepParams
from service.kinds.testing import SleepParams
from service.settings import Settings

KINDS = {name: import_module(module).KIND for name, module in {**KIND_MODULES, **TEST_KIND_MODULES}.items()}
REQUIRED = {"lp_check": {"p": 2, "q": 1}, "closed_loop_subspace": {"order": 2, "hankel_rows": 10}}
WRONG = {  # values of another JSON type that lax validation would have coerced
    int: [True, False, "3", 3.5, 3.0],
    float: [True, "0.5"],
    bool: [1, 0, "true", "false", 1.0],
}


def _base_type(annotation):
    """``int`` for ``int``, ``float`` for ``float | None``; None for lists, literals, ..."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        annotation = args[0] if len(args) == 1 else None
    return annotation if annotation in WRONG else None


CASES = [
    (kind, field, value)
    for kind, k in KINDS.items()
    for field, info in k.params_model.model_fields.items()
    if _base_type(info.annotation) is not None
    for value in WRONG[_base_type(info.annotation)]
]


def test_every_kind_uses_the_strict_base_and_has_typed_fields_to_check():
    for name, kind in KINDS.items():
        assert issubclass(kind.params_model, KindParams), name
        kind.params_model.model_validate(REQUIRED.get(name, {}))  # the minimal params are valid
    assert {kind for kind, _, _ in CASES} == set(KINDS)
    assert ("order_sweep", "max_order", True) in CASES and ("lp_check", "nonnegative", 1) in CASES


@pytest.mark.parametrize(("kind", "field", "value"), CASES)
def test_a_value_of_another_json_type_is_refused_naming_the_field(kind, field, value):
    with pytest.raises(ValidationError) as exc:
        KINDS[kind].params_model.model_validate({**REQUIRED.get(kind, {}), field: value})
    errors = exc.value.errors()
    assert [e["loc"] for e in errors] == [(field,)]
    assert errors[0]["type"] in ("int_type", "float_type", "bool_type")


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_unknown_param_names_are_refused(kind):
    with pytest.raises(ValidationError) as exc:
        KINDS[kind].params_model.model_validate({**REQUIRED.get(kind, {}), "max_ordr": 3})
    assert [(e["loc"], e["type"]) for e in exc.value.errors()] == [(("max_ordr",), "extra_forbidden")]


def test_what_strictness_still_accepts():
    assert SleepParams.model_validate({"seconds": 2, "fail_at": 0}).model_dump() == {
        "seconds": 2.0,  # an integer is a number
        "steps": 10,
        "fail_at": 0.0,
    }
    p = OrderSweepParams.model_validate({"max_order": 3, "method": "exact", "detrend": "none"})
    assert (p.max_order, p.method, p.detrend) == (3, "exact", "none")
    # the effective params the worker validates again (stored as JSON) pass the strict model
    assert OrderSweepParams.model_validate(p.model_dump(mode="json")) == p


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(Settings(SYSID_DATA_DIR=str(tmp_path)))) as c:
        yield c


def test_a_coercible_param_is_a_422_problem_with_the_field_location(client):
    n = 200
    rec = client.post("/v1/records", json={"dt": 0.1, "channels": {"u": [0.0] * n, "y": list(np.ones(n))}})
    assert rec.status_code == 201, rec.text
    spec = {"kind": "order_sweep", "record_id": rec.json()["id"], "inputs": ["u"], "outputs": ["y"]}
    for params, field, type_ in [
        ({"max_order": True}, "max_order", "int_type"),
        ({"max_order": "3"}, "max_order", "int_type"),
        ({"max_order": 3.0}, "max_order", "int_type"),
        ({"alpha": "0.05"}, "alpha", "float_type"),
        ({"max_order": 3, "maxorder": 3}, "maxorder", "extra_forbidden"),
    ]:
        r = client.post("/v1/jobs", json={**spec, "params": params})
        assert r.status_code == 422, (params, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
        body = r.json()
        assert [(e["loc"], e["type"]) for e in body["errors"]] == [(["body", "params", field], type_)]
        assert body["detail"].startswith(f"invalid params: {field}: ")
    assert client.get("/v1/jobs").json()["items"] == []  # nothing stored
