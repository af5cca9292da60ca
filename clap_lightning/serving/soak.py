"""A bounded soak of the policy server on localhost: the server in its own process, well-behaved HTTP and openpi
websocket clients, and abusive ones (malformed bodies and frames, clients that hang up mid-request), reporting
requests served, errors, latency percentiles and the server's memory growth (``benchmarks/bench_soak.py``)."""

from __future__ import annotations

import base64
import json
import multiprocessing as mp
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

TOKEN = "soak-token"
PROMPT = "put the bowl on the plate"


def tiny_policy(image_size: int = 64):
    """The policy served when no checkpoint is given: the tiny offline VLA-0 model (random weights), state-free."""
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.data.datamodule import DataMetadata
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.representations import Vla0Representation
    from clap_lightning.template import ActionUnits

    metadata = DataMetadata(
        ActionStats((-1.0,) * 7, (1.0,) * 7), ActionUnits(), ImagePreprocessing(image_size=image_size)
    )
    backbone = TinyBackbone()
    backbone.eval()
    return Policy(backbone, Vla0Representation(), metadata)


def _serve(checkpoint: str | None, port: int, websocket_port: int, max_batch: int) -> None:
    """The server process: ``create_app`` under uvicorn, as ``serve`` runs it (one torch thread)."""
    import torch
    import uvicorn

    from clap_lightning.policy import Policy
    from clap_lightning.serving.server import create_app

    torch.set_num_threads(1)
    policy = tiny_policy() if checkpoint is None else Policy.from_checkpoint(checkpoint)
    app = create_app(policy, token=TOKEN, max_batch=max_batch, max_body_mb=1.0, websocket_port=websocket_port)
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="error")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Tally:
    """What one kind of client saw: requests answered as expected, the others (with a sample), latencies."""

    served: int = 0
    errors: int = 0
    latencies: list[float] = field(default_factory=list)
    samples: list[str] = field(default_factory=list)
    kinds: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def ok(self, seconds: float | None = None, kind: str | None = None) -> None:
        with self.lock:
            self.served += 1
            if kind is not None:
                self.kinds.add(kind)
            if seconds is not None:
                self.latencies.append(seconds)

    def error(self, what: str) -> None:
        with self.lock:
            self.errors += 1
            if len(self.samples) < 5:
                self.samples.append(what[:200])

    def row(self) -> dict:
        ms = 1000 * np.asarray(self.latencies) if self.latencies else None
        return {
            "served": self.served,
            "errors": self.errors,
            "p50_ms": None if ms is None else round(float(np.percentile(ms, 50)), 1),
            "p99_ms": None if ms is None else round(float(np.percentile(ms, 99)), 1),
            "error_samples": self.samples,
            "kinds": sorted(self.kinds),
        }


def _frame(seed: int, size: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)


def _http_client(url: str, tally: Tally, until: float, seed: int) -> None:
    from clap_lightning.serving.client import PolicyClient

    with PolicyClient(url, token=TOKEN) as client:
        while time.monotonic() < until:
            start = time.perf_counter()
            try:
                chunk = client.act(_frame(seed), _frame(seed + 1), PROMPT)
                if np.asarray(chunk).shape != (8, 7):
                    raise ValueError(f"chunk of shape {np.asarray(chunk).shape}")
                tally.ok(time.perf_counter() - start)
            except Exception as error:  # noqa: BLE001 - counted and sampled
                tally.error(f"{type(error).__name__}: {error}")
            seed += 2


def _openpi_client(port: int, tally: Tally, until: float, seed: int) -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    while time.monotonic() < until:
        obs = {
            "observation/image": _frame(seed),
            "observation/wrist_image": _frame(seed + 1),
            "prompt": PROMPT,
        }
        start = time.perf_counter()
        try:
            actions = policy.infer(obs)["actions"]
            if actions.shape != (8, 7):
                raise ValueError(f"actions of shape {actions.shape}")
            tally.ok(time.perf_counter() - start)
        except Exception as error:  # noqa: BLE001
            tally.error(f"{type(error).__name__}: {error}")
        seed += 2


def _malformed_http(url: str) -> list[tuple[str, Callable]]:
    """(name, () -> status) of requests that must be refused with a 4xx."""
    import httpx

    headers = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}
    good = {"agentview": _frame(0, 8).tolist(), "wrist": _frame(1, 8).tolist(), "instruction": PROMPT}

    def post(body, extra=None):
        return lambda: (
            httpx.post(f"{url}/act", content=body, headers={**headers, **(extra or {})}).status_code
        )

    return [
        ("not json", post(b"{not json")),
        ("not utf-8", post(b"\xff\xfe\x00")),
        ("a json list", post(b"[1, 2, 3]")),
        ("no instruction", post(json.dumps({k: good[k] for k in ("agentview", "wrist")}))),
        ("flat image", post(json.dumps({**good, "agentview": [1, 2, 3]}))),
        ("bad base64", post(json.dumps({**good, "agentview": "%%%"}))),
        ("not a png", post(json.dumps({**good, "wrist": base64.b64encode(b"GIF89a....").decode()}))),
        ("body over the limit", post(b"x" * (2 << 20))),
        ("wrong token", post(json.dumps(good), {"Authorization": "Bearer wrong"})),
    ]


def _hang_up_http(port: int, seed: int) -> None:
    """Send a request's headers and half its declared body, then close the connection."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        body = json.dumps({"agentview": _frame(seed, 16).tolist(), "instruction": PROMPT}).encode()
        head = (
            f"POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        s.sendall(head.encode() + body[: len(body) // 2])


def _hang_up_after_request(port: int, seed: int) -> None:
    """Send a whole valid request and close before the answer (the server computes, then writes to nobody)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        good = {
            "agentview": _frame(seed, 16).tolist(),
            "wrist": _frame(seed, 16).tolist(),
            "instruction": PROMPT,
        }
        body = json.dumps(good).encode()
        head = (
            f"POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        s.sendall(head.encode() + body)


def _malformed_openpi(port: int) -> list[tuple[str, Callable]]:
    """(name, () -> True when refused as the protocol says): a text message starting with the 4xx status."""
    from websockets.sync.client import connect

    from clap_lightning.serving.openpi import packb

    def answer(message) -> Callable:
        def send() -> bool:
            with connect(
                f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Api-Key {TOKEN}"}
            ) as ws:
                ws.recv(timeout=30)  # the metadata
                ws.send(message)
                reply = ws.recv(timeout=60)
                return isinstance(reply, str) and reply[:1] == "4"

        return send

    raw = _frame(0, 8)
    return [
        ("text frame", answer("hello")),
        ("not msgpack", answer(b"\xc1\xc1\xc1")),
        ("a msgpack list", answer(packb([1, 2]))),
        ("missing keys", answer(packb({"prompt": PROMPT}))),
        (
            "object dtype",
            answer(
                packb(
                    {
                        "observation/image": {
                            b"__ndarray__": True,
                            b"data": b"\0" * 8,
                            b"dtype": "|O",
                            b"shape": [1],
                        }
                    }
                )
            ),
        ),
        (
            "float image",
            answer(
                packb(
                    {
                        "observation/image": raw.astype(np.float32),
                        "observation/wrist_image": raw,
                        "prompt": PROMPT,
                    }
                )
            ),
        ),
        ("no api key", _refused_handshake(port)),
        ("message over the limit", _closed_with(port, b"x" * (2 << 20), 1009)),
        (
            "hang-up before the answer",
            _hang_up_openpi(
                port, packb({"observation/image": raw, "observation/wrist_image": raw, "prompt": PROMPT})
            ),
        ),
        ("bad frame", _bad_frame(port)),
    ]


def _closed_with(port: int, message: bytes, code: int) -> Callable:
    """Send ``message``; True when the server closes the connection with ``code``."""

    def send() -> bool:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        with connect(
            f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Api-Key {TOKEN}"}
        ) as ws:
            ws.recv(timeout=30)
            try:
                ws.send(message)
                ws.recv(timeout=60)
            except ConnectionClosed as error:
                return error.rcvd is not None and error.rcvd.code == code
        return False

    return send


def _hang_up_openpi(port: int, message: bytes) -> Callable:
    """Send a valid observation and close at once, before its answer."""

    def send() -> bool:
        from websockets.sync.client import connect

        with connect(
            f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Api-Key {TOKEN}"}
        ) as ws:
            ws.recv(timeout=30)
            ws.send(message)
        return True

    return send


def _refused_handshake(port: int) -> Callable:
    def send() -> bool:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        try:
            with connect(f"ws://127.0.0.1:{port}"):
                return False
        except InvalidStatus as error:
            return error.response.status_code == 401

    return send


def _bad_frame(port: int) -> Callable:
    """A raw websocket frame with a reserved opcode after a valid handshake: the server must close with 1002."""

    def send() -> bool:
        key = base64.b64encode(os.urandom(16)).decode()
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            s.sendall(
                (
                    f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                    f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nAuthorization: Api-Key {TOKEN}\r\n\r\n"
                ).encode()
            )
            received = b""
            while b"\r\n\r\n" not in received:  # the 101 answer first: a frame sent with the request is lost
                piece = s.recv(65536)
                if not piece:
                    return False
                received += piece
            s.sendall(b"\x83\x80\x00\x00\x00\x00")  # FIN, opcode 3 (reserved), masked, empty
            while piece := s.recv(65536):
                received += piece
        return 1002 in _close_codes(received.partition(b"\r\n\r\n")[2])

    return send


def _close_codes(data: bytes) -> list[int]:
    """The status codes of the close frames in a server's unmasked websocket byte stream."""
    codes = []
    while len(data) >= 2:
        opcode, length, at = data[0] & 0x0F, data[1] & 0x7F, 2
        if length == 126:
            length, at = int.from_bytes(data[2:4], "big"), 4
        elif length == 127:
            length, at = int.from_bytes(data[2:10], "big"), 10
        payload, data = data[at : at + length], data[at + length :]
        if opcode == 8 and len(payload) >= 2:
            codes.append(int.from_bytes(payload[:2], "big"))
    return codes


def malformed_cases(url: str, port: int, ws_port: int) -> list[tuple[str, Callable[[], bool]]]:
    """(name, () -> True when the server refused it as it should) of every abusive request the soak sends."""
    cases = [(f"http {n}", lambda f=f: 400 <= f() < 500) for n, f in _malformed_http(url)]
    cases += [(f"openpi {n}", f) for n, f in _malformed_openpi(ws_port)]
    cases += [("http hang-up mid-body", lambda: _hang_up_http(port, 0) or True)]
    cases += [("http hang-up before the answer", lambda: _hang_up_after_request(port, 1) or True)]
    return cases


def _abuser(url: str, port: int, ws_port: int, tally: Tally, until: float, first: int) -> None:
    """Cycle through ``malformed_cases`` from case ``first`` until ``until``; each refused as expected counts."""
    cases = malformed_cases(url, port, ws_port)
    i = first
    while time.monotonic() < until:
        name, case = cases[i % len(cases)]
        try:
            if case():
                tally.ok(kind=name)
            else:
                tally.error(f"{name}: not refused as expected")
        except Exception as error:  # noqa: BLE001
            tally.error(f"{name}: {type(error).__name__}: {error}")
        i += 1


def run_soak(
    seconds: float = 60.0,
    http_clients: int = 8,
    openpi_clients: int = 4,
    abusers: int = 2,
    checkpoint: str | None = None,
    max_batch: int = 8,
    warmup_s: float = 5.0,
    startup_timeout_s: float = 300.0,
) -> dict:
    """Serve ``checkpoint`` (None: ``tiny_policy``) in a spawned process and drive it for ``seconds``.

    Returns per client kind (``http``, ``openpi``, ``malformed``) the requests served as expected, the errors
    (with samples) and the latency p50 / p99 of the well-behaved ones, the server's RSS after ``warmup_s`` of load
    and at the end (``rss_growth_mib``), and whether it still answers ``/health`` (``alive``).
    """
    import httpx
    import psutil

    port, ws_port = free_port(), free_port()
    process = mp.get_context("spawn").Process(
        target=_serve, args=(checkpoint, port, ws_port, max_batch), daemon=True, name="soak-server"
    )
    process.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + startup_timeout_s
        while True:
            try:
                if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if not process.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the soak server did not start (exit code {process.exitcode})")
            time.sleep(0.2)
        server = psutil.Process(process.pid)
        tallies = {"http": Tally(), "openpi": Tally(), "malformed": Tally()}
        until = time.monotonic() + seconds
        threads = [
            threading.Thread(target=_http_client, args=(url, tallies["http"], until, 100 * i))
            for i in range(http_clients)
        ]
        threads += [
            threading.Thread(
                target=_openpi_client, args=(ws_port, tallies["openpi"], until, 10_000 + 100 * i)
            )
            for i in range(openpi_clients)
        ]
        threads += [
            threading.Thread(target=_abuser, args=(url, port, ws_port, tallies["malformed"], until, 7 * i))
            for i in range(abusers)
        ]
        for thread in threads:
            thread.start()
        time.sleep(min(warmup_s, seconds / 2))
        rss_start = server.memory_info().rss
        for thread in threads:
            thread.join(timeout=seconds + 300)
        rss_end = server.memory_info().rss
        alive = process.is_alive() and httpx.get(f"{url}/health", timeout=30).status_code == 200
        served_by_server = httpx.get(f"{url}/health", timeout=30).json()["served"] if alive else None
    finally:
        process.terminate()
        process.join(timeout=30)
        if process.is_alive():
            process.kill()
    return {
        "seconds": seconds,
        "clients": {"http": http_clients, "openpi": openpi_clients, "abusers": abusers},
        **{kind: tally.row() for kind, tally in tallies.items()},
        "server_served": served_by_server,
        "rss_start_mib": round(rss_start / 2**20, 1),
        "rss_end_mib": round(rss_end / 2**20, 1),
        "rss_growth_mib": round((rss_end - rss_start) / 2**20, 1),
        "alive": alive,
    }
