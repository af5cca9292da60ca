"""openpi's websocket policy protocol (what ``openpi-client``'s ``WebsocketClientPolicy`` speaks), served beside
``/act`` by ``serve --websocket_port PORT``.

The wire format: the server sends its metadata as one binary msgpack message when a client connects; then each
binary message from the client is an observation dict and the server answers it with one binary message, the
action dict. NumPy arrays travel as msgpack maps ``{"__ndarray__": True, "data": raw bytes, "dtype": dtype.str,
"shape": [...]}`` (NumPy scalars as ``{"__npgeneric__": True, "data": value, "dtype": ...}``), keys as bytes.
An error is answered with a text message (the client raises it). ``GET /healthz`` on the port answers 200.
The token is accepted as ``Authorization: Api-Key <token>`` (what openpi-client sends for ``api_key``) or
``Bearer <token>``.
"""

from __future__ import annotations

import hmac
import logging
import time
from dataclasses import dataclass
from http import HTTPStatus

import numpy as np

log = logging.getLogger(__name__)


# -- msgpack with NumPy arrays ----------------------------------------------------------------------------
# The wire format of ``openpi_client.msgpack_numpy``, written here rather than imported from openpi-client, for
# two reasons (openpi-client 0.1.2): its ``unpack_array`` builds an array of whatever dtype the message names
# from the message's bytes, object dtype included, so a crafted observation makes the server read arbitrary
# pointers (it segfaults); and openpi-client requires ``numpy<2``, which the ``serve`` extra should not impose.
# ``tests/serving/test_openpi.py`` drives this server with openpi-client's own client, so the formats stay the same.


def _encode(value):
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "VOc":
            raise TypeError(f"cannot send a NumPy array of dtype {value.dtype}")
        return {
            b"__ndarray__": True,
            b"data": value.tobytes(),
            b"dtype": value.dtype.str,
            b"shape": value.shape,
        }
    if isinstance(value, np.generic):
        return {b"__npgeneric__": True, b"data": value.item(), b"dtype": value.dtype.str}
    raise TypeError(f"cannot send a {type(value).__name__} over msgpack")


def _decode(value: dict):
    if b"__ndarray__" in value:
        dtype = np.dtype(value[b"dtype"])
        if dtype.kind in "VOc":
            raise ValueError(f"refusing a NumPy array of dtype {dtype}")
        return np.frombuffer(value[b"data"], dtype=dtype).reshape(value[b"shape"])
    if b"__npgeneric__" in value:
        return np.dtype(value[b"dtype"]).type(value[b"data"])
    return value


def packb(value) -> bytes:
    import msgpack

    return msgpack.packb(value, default=_encode)


def unpackb(data: bytes):
    import msgpack

    return msgpack.unpackb(data, object_hook=_decode)


# -- observations -----------------------------------------------------------------------------------------


@dataclass
class OpenpiKeys:
    """Where the policy's inputs are in an openpi observation dict (defaults: openpi's LIBERO example client).

    Args:
        image: the third-person camera (H×W×3 or 3×H×W uint8, upright).
        wrist_image: the wrist camera.
        state: the robot state (LIBERO: eef position, eef axis-angle, two finger positions); read only when the
            policy was trained with the state.
        prompt: the instruction.
    """

    image: str = "observation/image"
    wrist_image: str = "observation/wrist_image"
    state: str = "observation/state"
    prompt: str = "prompt"


def _key(obs: dict, key: str):
    if key in obs:
        return obs[key]
    raw = key.encode()
    if raw in obs:
        return obs[raw]
    raise KeyError(key)


def _image(value, key: str) -> np.ndarray:
    from clap_lightning.serving.requests import RequestError, check_image_shape

    array = np.asarray(value)
    if array.ndim == 3 and array.shape[0] == 3 and array.shape[-1] != 3:
        array = np.transpose(array, (1, 2, 0))  # openpi's image_tools may hand CHW
    check_image_shape(array, key, accepted="H×W×3 (or 3×H×W)")
    if array.dtype != np.uint8:
        raise RequestError(422, f"{key}: image dtype {array.dtype}; send uint8 (0..255)")
    return np.ascontiguousarray(array)


def observation_from_openpi(obs, keys: OpenpiKeys, state_dim: int | None):
    """An openpi observation dict → (Observation, stream); ``RequestError`` naming the key on anything wrong."""
    from clap_lightning.observation import Observation
    from clap_lightning.serving.requests import RequestError, check_instruction

    if not isinstance(obs, dict):
        raise RequestError(422, f"the observation must be a dict, got {type(obs).__name__}")
    values = {}
    for name in ("image", "wrist_image", "prompt"):
        key = getattr(keys, name)
        try:
            values[name] = _key(obs, key)
        except KeyError:
            present = sorted(k.decode() if isinstance(k, bytes) else str(k) for k in obs)
            raise RequestError(
                422, f"missing key {key!r} (serve --openpi_keys.{name}); the observation has {present}"
            ) from None
    prompt = values["prompt"]
    if isinstance(prompt, bytes):
        prompt = prompt.decode()
    if isinstance(prompt, np.ndarray) and prompt.ndim == 0:
        prompt = str(prompt)
    prompt = check_instruction(prompt, keys.prompt)
    state = None
    if state_dim is not None:
        try:
            raw = _key(obs, keys.state)
        except KeyError:
            raise RequestError(
                422,
                f"missing key {keys.state!r}: this policy was trained with the robot state ({state_dim} numbers)",
            ) from None
        state = np.asarray(raw, dtype=np.float32).reshape(-1)
        if len(state) != state_dim or not np.isfinite(state).all():
            raise RequestError(
                422,
                f"{keys.state}: {len(state)} numbers (finite: {bool(np.isfinite(state).all())}), "
                f"the policy was trained on {state_dim}",
            )
    stream = obs.get("stream", obs.get(b"stream"))
    if isinstance(stream, bytes):
        stream = stream.decode()
    if stream is not None and not isinstance(stream, str):
        raise RequestError(422, "stream: must be a string naming the observation stream (e.g. the robot)")
    observation = Observation(
        _image(values["image"], keys.image), _image(values["wrist_image"], keys.wrist_image), prompt, state
    )
    return observation, stream


# -- the server -------------------------------------------------------------------------------------------


def authorized(header: str | None, token: str | None) -> bool:
    """Constant-time check of ``Api-Key <token>`` or ``Bearer <token>``; True when no token is set."""
    if token is None:
        return True
    if not header:
        return False
    scheme, _, value = header.partition(" ")
    if scheme.lower() not in ("api-key", "bearer"):
        return False
    return hmac.compare_digest(value.strip().encode(), token.encode())


async def _unless_closed(connection, work):
    """Await ``work``; None (and ``work`` cancelled) when the connection closes first."""
    import asyncio

    task, closed = asyncio.ensure_future(work), asyncio.ensure_future(connection.wait_closed())
    done, _ = await asyncio.wait({task, closed}, return_when=asyncio.FIRST_COMPLETED)
    if task in done:
        closed.cancel()
        return task.result()
    task.cancel()
    return None


async def serve_websocket(
    submit,
    metadata: dict,
    keys: OpenpiKeys,
    state_dim,
    token,
    host: str,
    port: int,
    max_size: int | None = None,
):
    """Start openpi's websocket protocol on ``host:port``; returns the ``websockets`` server (close it to stop).
    A message over ``max_size`` bytes (``serve --max_body_mb``, as for ``/act``) closes its connection with 1009;
    a client that closes while its observation waits in the queue takes it out (no forward is spent on it).

    ``submit(observation, stream)`` is the HTTP server's coroutine that queues one observation for the batching
    worker and returns its result dict; every connection runs in the event loop, never blocking it.
    """
    from websockets.asyncio.server import serve
    from websockets.exceptions import ConnectionClosed

    from clap_lightning.serving.requests import RequestError

    def process_request(connection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if not authorized(request.headers.get("Authorization"), token):
            return connection.respond(
                HTTPStatus.UNAUTHORIZED, "missing or wrong api key (openpi-client: api_key=<token>)\n"
            )
        return None

    hello = packb(metadata)

    async def handler(connection) -> None:
        await connection.send(hello)
        while True:
            try:
                message = await connection.recv()
            except ConnectionClosed:
                return
            received = time.perf_counter()
            try:
                if isinstance(message, str):
                    raise RequestError(400, "send observations as binary msgpack messages, not text")
                try:
                    obs = unpackb(message)
                except Exception as error:  # noqa: BLE001 - any decoding failure is the client's
                    raise RequestError(
                        400, f"the message is not msgpack ({type(error).__name__}: {error})"
                    ) from error
                observation, stream = observation_from_openpi(obs, keys, state_dim)
                result = await _unless_closed(connection, submit(observation, stream))
                if result is None:
                    return
            except RequestError as error:
                await connection.send(f"{error.status}: {error}")
                continue
            except Exception as error:  # noqa: BLE001 - the policy failed: tell this client, keep serving
                await connection.send(f"500: the policy failed: {type(error).__name__}: {error}")
                continue
            total = time.perf_counter() - received
            result["timing"]["total_s"] = total
            answer = {
                "actions": np.asarray(result.pop("actions"), dtype=np.float32),
                **result,
                "server_timing": {
                    "infer_ms": 1000 * result["timing"]["inference_s"],
                    "total_ms": 1000 * total,
                },
            }
            try:
                await connection.send(packb(answer))
            except ConnectionClosed:
                return

    server = await serve(
        handler, host, port, process_request=process_request, compression=None, max_size=max_size
    )
    log.info("openpi websocket protocol on ws://%s:%d", host, port)
    return server
