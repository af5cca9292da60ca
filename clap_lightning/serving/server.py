"""A policy behind HTTP (FastAPI, imported only when serving): the app that ``serve`` runs with uvicorn.

``POST /act`` takes two camera images (base64 PNG/JPEG or nested H×W×3 arrays), the instruction and an optional
state, and returns the action chunk in env units with the generated text and timings. Requests are queued and
one model worker batches whatever is waiting (up to ``max_batch``), so concurrent clients share forward passes.
``GET /health`` is open; ``/act`` and ``/info`` need ``Authorization: Bearer <token>`` when a token is set.
``serve --websocket_port`` adds openpi's websocket protocol (``clap_lightning.serving.openpi``).
"""

# No `from __future__ import annotations`: FastAPI resolves the handlers' `Request` annotation at runtime.
import contextlib
import dataclasses
import hmac
import json
import logging
import time

from clap_lightning.serving.requests import RequestError, parse_request

log = logging.getLogger(__name__)


class _Disconnected(Exception):
    pass


async def _unless_disconnected(request, work, poll_s: float = 0.25):
    """Await ``work`` (a coroutine); when the client disconnects first, cancel it (a queued request then never
    reaches the model) and raise ``_Disconnected``."""
    import asyncio

    task = asyncio.ensure_future(work)
    while True:
        done, _ = await asyncio.wait({task}, timeout=poll_s)
        if done:
            return task.result()
        if await request.is_disconnected():
            task.cancel()
            raise _Disconnected()


def policy_info(policy, fingerprint: str) -> dict:
    return {
        **policy.spec().to_dict(),
        "horizon": policy.horizon,
        "action_dim": policy.representation.action_dim,
        "fast_decoding": policy.fast_decoding,
        "decoding": policy.decoding(),
        "fingerprint": fingerprint,
    }


def create_app(
    policy,
    token: str | None = None,
    max_batch: int = 8,
    max_body_mb: float = 16.0,
    fingerprint: str = "",
    websocket_port: int | None = None,
    websocket_host: str = "127.0.0.1",
    openpi_keys=None,
):
    """The FastAPI app serving a Policy (see the module docstring for the endpoints).

    Args:
        policy: the loaded ``Policy``.
        token: bearer token required on ``/act`` and ``/info``; None serves without authentication.
        max_batch: most queued requests one forward batch answers.
        max_body_mb: larger request bodies are refused with 413.
        fingerprint: identifies the loaded checkpoint in ``/info`` (``spec.checkpoint_digest``).
        websocket_port: also speak openpi's websocket protocol on this port (``clap_lightning.serving.openpi``),
            answered through the same batching queue; None: HTTP only.
        websocket_host: interface of the websocket port.
        openpi_keys: an ``OpenpiKeys`` (where the images, state and prompt are in openpi observations).
    """
    from fastapi import Depends, FastAPI, Request
    from fastapi.responses import JSONResponse
    from fastapi.security import HTTPBearer

    from clap_lightning.serving.batching import BatchingQueue
    from clap_lightning.serving.schema import ERRORS, ActRequest, ActResponse, Health

    # Declared for the OpenAPI page (the lock on /act and /info); the check itself is `_unauthorized`,
    # so that a refusal keeps this API's error body.
    bearer = HTTPBearer(auto_error=False, description="serve --token / $CLAP_LIGHTNING_TOKEN")

    state_stats = policy.metadata.state_stats
    state_dim = None if state_stats is None else state_stats.dim
    batches = BatchingQueue(policy, max_batch)
    limit = int(max_body_mb * 2**20)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        batches.start()
        websocket = None
        if websocket_port is not None:
            from clap_lightning.serving.openpi import OpenpiKeys, serve_websocket

            metadata = {**policy_info(policy, fingerprint), "protocol": "openpi websocket + msgpack"}
            keys = openpi_keys if openpi_keys is not None else OpenpiKeys()
            metadata["openpi_keys"] = dataclasses.asdict(keys)
            websocket = await serve_websocket(
                batches.submit, metadata, keys, state_dim, token, websocket_host, websocket_port, limit
            )
        yield
        if websocket is not None:
            websocket.close()
            await websocket.wait_closed()
        batches.stop()

    app = FastAPI(title="clap_lightning policy", lifespan=lifespan)

    def refuse(status: int, message: str) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status)

    @app.get("/health", response_model=Health)
    async def health() -> dict:
        return {"status": "ok", "queued": batches.queued, "served": batches.served}

    @app.get("/info", responses={401: ERRORS[401]}, dependencies=[Depends(bearer)])
    async def info(request: Request):
        if (denied := _unauthorized(request, token)) is not None:
            return denied
        return policy_info(policy, fingerprint)

    @app.post(
        "/act",
        response_model=ActResponse,
        responses=ERRORS,
        dependencies=[Depends(bearer)],
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {"application/json": {"schema": ActRequest.model_json_schema()}},
            }
        },
    )
    async def act(request: Request):
        received = time.perf_counter()
        if (denied := _unauthorized(request, token)) is not None:
            return denied
        try:
            observation, stream = parse_request(await _read_json_body(request, limit), state_dim)
        except RequestError as error:
            return refuse(error.status, str(error))
        try:
            result = await _unless_disconnected(request, batches.submit(observation, stream))
        except _Disconnected:
            log.info("a client hung up before its /act answer; its request is dropped from the queue")
            return refuse(400, "the client disconnected before its answer")
        except Exception as error:  # noqa: BLE001
            return refuse(500, f"the policy failed: {type(error).__name__}: {error}")
        result["timing"]["total_s"] = time.perf_counter() - received
        return result

    return app


def _unauthorized(request, token: str | None):
    """The 401 answer to a request without the bearer ``token`` (compared in constant time), None when it has it
    or no token is set."""
    from fastapi.responses import JSONResponse

    if token is None:
        return None
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token.encode()):
        reason = "missing" if not header else "wrong"
        return JSONResponse(
            {"error": f"{reason} bearer token (send 'Authorization: Bearer <token>')"},
            status_code=401,
            headers={"WWW-Authenticate": "Bearer"},
        )
    return None


async def _read_json_body(request, limit: int):
    """The request body parsed as JSON; ``RequestError`` 413 past ``limit`` bytes (declared or streamed), 400 when
    the client hangs up mid-body or the body is not JSON."""
    from starlette.requests import ClientDisconnect

    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise RequestError(
            413, f"request body of {int(declared)} bytes exceeds {limit} (serve --max_body_mb)"
        )
    body = b""
    try:
        async for piece in request.stream():
            body += piece
            if len(body) > limit:
                raise RequestError(413, f"request body exceeds {limit} bytes (serve --max_body_mb)")
    except ClientDisconnect:  # hung up mid-body: nobody reads an answer, and it is no server error
        log.info("a client hung up after %d bytes of its /act body", len(body))
        raise RequestError(400, "the client disconnected before its body ended") from None
    try:
        return json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise RequestError(400, f"the body is not valid JSON ({error})") from error
