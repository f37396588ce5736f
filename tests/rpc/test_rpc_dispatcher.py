"""The dispatcher without sockets: handle_line() with a ClientContext."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
import structlog
from pydantic import BaseModel, Field

from cablectl.errors import RpcError, UnreachableError, UsageError
from cablectl.rpc import ClientContext, Dispatcher, ErrorCode, NoParams


class AddParams(BaseModel):
    a: float
    b: float = 0.0


class TargetParams(BaseModel):
    position_mm: list[float] = Field(min_length=3, max_length=3)


def make_dispatcher() -> Dispatcher:
    d = Dispatcher(default_timeout_s=2.0)

    @d.method("add")
    async def add(params: AddParams, ctx: ClientContext) -> float:
        return params.a + params.b

    @d.method("target")
    async def target(params: TargetParams, ctx: ClientContext) -> list[float]:
        return params.position_mm

    @d.method("crash")
    async def crash(params: NoParams, ctx: ClientContext) -> None:
        raise ZeroDivisionError("boom")

    @d.method("reject")
    async def reject(params: NoParams, ctx: ClientContext) -> None:
        raise RpcError(ErrorCode.REJECTED, "estop latched", {"estop": True})

    @d.method("nan")
    async def nan(params: NoParams, ctx: ClientContext) -> dict[str, float]:
        return {"x": float("nan")}

    @d.method("object")
    async def returns_object(params: NoParams, ctx: ClientContext) -> object:
        return object()

    @d.method("model")
    async def model(params: AddParams, ctx: ClientContext) -> AddParams:
        return params

    @d.method("slow", timeout_s=0.05)
    async def slow(params: NoParams, ctx: ClientContext) -> None:
        await asyncio.sleep(10)

    @d.method("own_timeout")
    async def own_timeout(params: NoParams, ctx: ClientContext) -> None:
        raise TimeoutError("device did not answer")

    @d.method("unreachable")
    async def unreachable(params: NoParams, ctx: ClientContext) -> None:
        raise UnreachableError("too far", nearest_position_m=(0.1, 0.0, 0.3))

    d.map_exception(
        UnreachableError,
        ErrorCode.UNREACHABLE,
        data=lambda exc: {"nearest_position_m": exc.nearest_position_m},
    )
    return d


async def _call(line: str | bytes) -> dict[str, Any] | None:
    ctx = ClientContext()
    out = await make_dispatcher().handle_line(line, ctx)
    if out is None:
        return None
    assert out.endswith(b"\n")
    assert out.count(b"\n") == 1
    result: dict[str, Any] = json.loads(out)
    return result


def _req(method: str, params: object = None, id_: object = 1) -> str:
    obj: dict[str, Any] = {"jsonrpc": "2.0", "method": method, "id": id_}
    if params is not None:
        obj["params"] = params
    return json.dumps(obj)


async def test_success() -> None:
    assert await _call(_req("add", {"a": 1, "b": 2.5})) == {
        "jsonrpc": "2.0",
        "result": 3.5,
        "id": 1,
    }


async def test_array_params_map_positionally() -> None:
    resp = await _call(_req("add", [4, 5]))
    assert resp is not None
    assert resp["result"] == 9
    resp = await _call(_req("add", [4, 5, 6]))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.INVALID_PARAMS


async def test_absent_params_use_defaults_and_no_params_refuses_extras() -> None:
    resp = await _call(_req("crash", {"unexpected": 1}))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.INVALID_PARAMS
    resp = await _call(_req("add"))  # "a" is required
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.INVALID_PARAMS
    assert resp["error"]["data"]["errors"][0]["loc"] == "a"


async def test_method_not_found() -> None:
    resp = await _call(_req("nope", id_="q"))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.METHOD_NOT_FOUND
    assert resp["id"] == "q"


@pytest.mark.parametrize(
    ("params", "loc"),
    [
        ({"a": "one"}, "a"),
        ({"a": None}, "a"),
        ({"position_mm": [1, 2]}, "position_mm"),
        ({"position_mm": [1, "x", 3]}, "position_mm[1]"),
    ],
)
async def test_invalid_params_report_field_paths(params: dict[str, Any], loc: str) -> None:
    method = "add" if "a" in params else "target"
    resp = await _call(_req(method, params, id_=11))
    assert resp is not None
    assert resp["id"] == 11
    err = resp["error"]
    assert err["code"] == ErrorCode.INVALID_PARAMS
    assert loc in [e["loc"] for e in err["data"]["errors"]]
    assert all(set(e) == {"loc", "msg", "type"} for e in err["data"]["errors"])


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
async def test_non_finite_params_are_invalid_params_with_the_id(literal: str) -> None:
    params = '{"position_mm":[0,' + literal + ",1]}"
    line = '{"jsonrpc":"2.0","method":"target","params":' + params + ',"id":8}'
    resp = await _call(line)
    assert resp is not None
    assert resp["id"] == 8
    assert resp["error"]["code"] == ErrorCode.INVALID_PARAMS
    assert resp["error"]["data"]["errors"][0]["loc"] == "position_mm[1]"


async def test_handler_crash_is_internal_error_and_logged() -> None:
    with structlog.testing.capture_logs() as logs:
        resp = await _call(_req("crash"))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.INTERNAL_ERROR
    assert "ZeroDivisionError" in resp["error"]["message"]
    assert any(e["event"] == "rpc handler failed" and e["method"] == "crash" for e in logs)


async def test_rpc_error_is_passed_through() -> None:
    resp = await _call(_req("reject"))
    assert resp is not None
    assert resp["error"] == {"code": -32002, "message": "estop latched", "data": {"estop": True}}


async def test_mapped_exception() -> None:
    resp = await _call(_req("unreachable"))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.UNREACHABLE
    assert resp["error"]["data"] == {"nearest_position_m": [0.1, 0.0, 0.3]}


@pytest.mark.parametrize("method", ["nan", "object"])
async def test_unencodable_result_is_internal_error(method: str) -> None:
    resp = await _call(_req(method))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.INTERNAL_ERROR
    assert resp["id"] == 1


async def test_pydantic_result_is_encoded() -> None:
    resp = await _call(_req("model", {"a": 1}))
    assert resp is not None
    assert resp["result"] == {"a": 1.0, "b": 0.0}


async def test_handler_timeout_vs_handler_raising_timeout() -> None:
    resp = await _call(_req("slow"))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.TIMEOUT
    resp = await _call(_req("own_timeout"))
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.INTERNAL_ERROR


async def test_notifications_are_never_answered() -> None:
    assert await _call('{"jsonrpc":"2.0","method":"add","params":{"a":1}}') is None
    assert await _call('{"jsonrpc":"2.0","method":"nope"}') is None
    assert await _call('{"jsonrpc":"2.0","method":"crash"}') is None
    assert await _call('{"jsonrpc":"2.0","method":"add","params":{"a":NaN}}') is None


async def test_bad_lines_are_answered() -> None:
    resp = await _call(b"{oops")
    assert resp is not None
    assert resp["error"]["code"] == ErrorCode.PARSE_ERROR
    assert resp["id"] is None


def test_registration_errors() -> None:
    d = Dispatcher()

    @d.method("ok")
    async def ok(params: AddParams, ctx: ClientContext) -> None:
        return None

    with pytest.raises(UsageError, match="already"):
        d.add_method("ok", ok)
    with pytest.raises(UsageError, match="reserved"):
        d.add_method("rpc.discover", ok)

    def sync_handler(params: AddParams, ctx: ClientContext) -> None:
        return None

    with pytest.raises(UsageError, match="async"):
        d.add_method("sync", sync_handler)  # type: ignore[arg-type]

    async def unannotated(params, ctx):  # type: ignore[no-untyped-def]
        return None

    with pytest.raises(UsageError, match="pydantic"):
        d.add_method("u", unannotated)
    d.add_method("explicit", unannotated, params=AddParams)

    async def one_arg(params: AddParams) -> None:
        return None

    with pytest.raises(UsageError, match="exactly"):
        d.add_method("one", one_arg)  # type: ignore[arg-type]
    assert sorted(d.methods) == ["explicit", "ok"]
    assert d.methods["explicit"].params_model is AddParams
