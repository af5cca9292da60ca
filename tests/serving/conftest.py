"""The serving tests' live policy server (the server's tests and the robot client example's)."""

from __future__ import annotations

import pytest

TOKEN = "s3cret"


@pytest.fixture(scope="module")
def server():
    """A real uvicorn on 127.0.0.1 serving a tiny VLA-0 policy behind ``TOKEN``, one per test module."""
    from clap_lightning.serving.server import create_app
    from tests.inference_helpers import free_port, serving
    from tests.policy.test_decoding import _policy

    app = create_app(_policy("vla0"), token=TOKEN, max_batch=4, max_body_mb=0.5, fingerprint="test")
    with serving(app, free_port()) as url:
        yield url
