"""openpi's websocket protocol beside /act, driven by the real `openpi-client` package as the client."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

pytest.importorskip("openpi_client", reason="needs openpi-client (the test extra)")

TOKEN = "s3cret"
PROMPT = "put the bowl on the plate"


def _state_policy():
    """The tiny VLA-0 policy, trained (per its metadata) with the 8-number LIBERO robot state."""
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.data.datamodule import DataMetadata
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.representations import Vla0Representation
    from clap_lightning.template import ActionUnits

    metadata = DataMetadata(
        ActionStats((-1.0,) * 7, (1.0,) * 7),
        ActionUnits(),
        ImagePreprocessing(image_size=64),
        state_stats=ActionStats((-1.0,) * 8, (1.0,) * 8),
    )
    backbone = TinyBackbone()
    backbone.eval()
    return Policy(backbone, Vla0Representation(), metadata)


@pytest.fixture(scope="module")
def served():
    from clap_lightning.serving.server import create_app
    from tests.inference_helpers import free_port, serving

    policy = _state_policy()
    ws_port = free_port()
    app = create_app(policy, token=TOKEN, max_batch=4, fingerprint="test", websocket_port=ws_port)
    with serving(app, free_port()) as http:
        yield policy, http, ws_port


def _obs(seed: int, chw: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    image, wrist = (rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(2))
    if chw:
        image, wrist = image.transpose(2, 0, 1), wrist.transpose(2, 0, 1)
    state = rng.uniform(-0.5, 0.5, 8).astype(np.float32)
    return {
        "observation/image": image,
        "observation/wrist_image": wrist,
        "observation/state": state,
        "prompt": PROMPT,
    }


def test_openpi_client_gets_metadata_and_the_policy_chunk(served):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from clap_lightning.observation import Observation

    policy, _, port = served
    client = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    metadata = client.get_server_metadata()
    assert metadata["horizon"] == 8 and metadata["fingerprint"] == "test"
    assert metadata["openpi_keys"]["image"] == "observation/image"
    obs = _obs(0)
    answer = client.infer(obs)
    assert answer["actions"].shape == (8, 7) and answer["actions"].dtype == np.float32
    assert answer["status"] in ("ok", "repaired") and len(answer["text"].split()) == 56
    assert answer["server_timing"]["infer_ms"] > 0
    expected = policy.act(
        Observation(
            obs["observation/image"], obs["observation/wrist_image"], PROMPT, obs["observation/state"]
        )
    )
    np.testing.assert_allclose(answer["actions"], expected[0] if expected.ndim == 3 else expected, atol=1e-6)
    # the same observation with 3×H×W images (openpi's image tools may send them so) gives the same chunk
    np.testing.assert_array_equal(client.infer(_obs(0, chw=True))["actions"], answer["actions"])


def test_errors_name_the_key_and_the_connection_survives(served):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    _, _, port = served
    client = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
    obs = _obs(1)
    del obs["prompt"]
    with pytest.raises(RuntimeError, match="422: missing key 'prompt' \\(serve --openpi_keys.prompt\\)"):
        client.infer(obs)
    obs = _obs(1)
    obs["observation/state"] = np.zeros(5, np.float32)
    with pytest.raises(RuntimeError, match="observation/state: 5 numbers .* trained on 8"):
        client.infer(obs)
    obs = _obs(1)
    obs["observation/image"] = obs["observation/image"].astype(np.float32)
    with pytest.raises(RuntimeError, match="observation/image: image dtype float32; send uint8"):
        client.infer(obs)
    assert client.infer(_obs(1))["actions"].shape == (8, 7)


def test_api_key_is_required_and_health_is_open(served):
    import httpx
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from websockets.exceptions import InvalidStatus

    _, http, port = served
    for key in (None, "wrong"):
        with pytest.raises(InvalidStatus, match="401"):
            WebsocketClientPolicy("127.0.0.1", port, api_key=key)
    assert httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200
    assert httpx.get(f"{http}/info", headers={"Authorization": f"Bearer {TOKEN}x"}).status_code == 401


def test_concurrent_websocket_and_http_clients_share_the_batching_queue(served):
    import httpx
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    _, http, port = served
    before = httpx.get(f"{http}/health").json()["served"]

    def one(seed: int) -> tuple:
        client = WebsocketClientPolicy("127.0.0.1", port, api_key=TOKEN)
        return client.infer(_obs(seed))["actions"].shape

    with ThreadPoolExecutor(6) as pool:
        shapes = list(pool.map(one, range(6)))
    assert shapes == [(8, 7)] * 6
    assert httpx.get(f"{http}/health").json()["served"] == before + 6


def test_the_server_refuses_arrays_built_from_raw_pointers():
    import msgpack

    from clap_lightning.serving.openpi import unpackb

    # openpi-client's own decoder would build this object array from the bytes (pointers) and crash
    message = {b"__ndarray__": True, b"data": b"\x10" * 8, b"dtype": "|O", b"shape": [1]}
    with pytest.raises(ValueError, match="refusing a NumPy array of dtype object"):
        unpackb(msgpack.packb({"observation/image": message}))
