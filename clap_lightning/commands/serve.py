"""``python -m clap_lightning serve``: a trained policy behind HTTP (``clap_lightning.serving.server``) and,
optionally, openpi's websocket protocol."""

from __future__ import annotations

from clap_lightning.serving.openpi import OpenpiKeys


def serve(
    checkpoint: str,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    token_env: str | None = "CLAP_LIGHTNING_TOKEN",
    max_batch: int = 8,
    max_body_mb: float = 16.0,
    device: str | None = None,
    fast_decoding: bool = True,
    threads: int | None = None,
    websocket_port: int | None = None,
    openpi_keys: OpenpiKeys = OpenpiKeys(),  # noqa: B008 - a frozen default, rendered as nested options
) -> None:
    """Serve a trained policy over HTTP (and, with ``websocket_port``, openpi's websocket protocol).

    Args:
        checkpoint: a Lightning checkpoint from ``fit`` or a folder from ``export``.
        host: interface to bind (``0.0.0.0`` for every interface).
        port: TCP port.
        token: bearer token required on ``/act`` and ``/info`` (prefer ``token_env``: command lines are visible).
        token_env: environment variable holding the token when ``token`` is not given.
        max_batch: most queued requests answered by one batched forward.
        max_body_mb: request bodies above this many MiB are refused (413).
        device: ``cpu``, ``cuda`` ...; None: CUDA when available, else the CPU (as in ``evaluate``).
        fast_decoding: draft-and-verify decoding (token-identical to ``generate``).
        threads: torch CPU threads (None leaves torch's default).
        websocket_port: also serve openpi's websocket + msgpack protocol on this port (``openpi-client``'s
            ``WebsocketClientPolicy(host, port, api_key=token)``), through the same batching queue.
        openpi_keys: the observation keys of the openpi protocol (defaults: openpi's LIBERO client).
    """
    import os

    import torch
    import uvicorn

    from clap_lightning.policy import Policy
    from clap_lightning.serving.server import create_app
    from clap_lightning.spec import checkpoint_digest

    if threads is not None:
        torch.set_num_threads(threads)
    if token is None and token_env:
        token = os.environ.get(token_env) or None
    policy = Policy.from_checkpoint(
        checkpoint, device=Policy.default_device(device), fast_decoding=fast_decoding
    )
    app = create_app(
        policy,
        token=token,
        max_batch=max_batch,
        max_body_mb=max_body_mb,
        fingerprint=checkpoint_digest(checkpoint),
        websocket_port=websocket_port,
        websocket_host=host,
        openpi_keys=openpi_keys,
    )
    uvicorn.run(app, host=host, port=port, log_level="info")
