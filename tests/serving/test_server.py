"""The policy server: a real uvicorn on 127.0.0.1, real HTTP round-trips, 4xx for bad requests, bearer token."""

from __future__ import annotations

import base64
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from tests.serving.conftest import TOKEN


def _frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (32, 32, 3), dtype=np.uint8)


def test_health_is_open_and_info_needs_the_token(server):
    import httpx

    assert httpx.get(f"{server}/health").json()["status"] == "ok"
    assert httpx.get(f"{server}/info").status_code == 401
    assert httpx.get(f"{server}/info", headers={"Authorization": "Bearer wrong"}).status_code == 401
    from clap_lightning.serving.client import PolicyClient

    with PolicyClient(server, token=TOKEN) as client:
        info = client.info()
    assert info["representation"]["class_path"].endswith("Vla0Representation")
    assert (
        info["horizon"] == 8 and len(info["metadata"]["stats"]["min"]) == 7 and info["fingerprint"] == "test"
    )
    assert info["decoding"]["sampling"] is False and info["decoding"]["penalties"] is None
    assert info["decoding"]["checkpoint_generation_config"].startswith("not applied")


def test_act_round_trip_png_and_arrays(server):
    from clap_lightning.serving.client import PolicyClient

    with PolicyClient(server, token=TOKEN) as client:
        answer = client.act_with_details(_frame(0), _frame(1), "put the bowl on the plate", state=[0.0] * 8)
        assert np.asarray(answer["actions"]).shape == (8, 7)
        assert answer["status"] == "ok" and len(answer["text"].split()) == 56
        assert answer["timing"]["total_s"] >= answer["timing"]["inference_s"] > 0
    import httpx

    body = {
        "agentview": _frame(0).tolist(),
        "wrist": _frame(1).tolist(),
        "instruction": "put the bowl on the plate",
    }
    raw = httpx.post(f"{server}/act", json=body, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=120)
    assert raw.status_code == 200
    assert raw.json()["actions"] == answer["actions"]  # PNG is lossless: the same pixels, the same chunk


@pytest.mark.parametrize(
    ("change", "status", "words"),
    [
        ({"instruction": None}, 422, "instruction"),
        ({"wrist": "not base64!"}, 422, "wrist"),
        ({"wrist": base64.b64encode(b"not an image").decode()}, 422, "wrist"),
        ({"agentview": np.zeros((4, 4), np.uint8).tolist()}, 422, "agentview"),
        ({"agentview": [[[300, 0, 0]] * 4] * 4}, 422, "0..255"),
        ({"state": "high"}, 422, "state"),
        ({"colour": 1}, 422, "unknown"),
    ],
)
def test_bad_requests_are_4xx_naming_the_field(server, change, status, words):
    import httpx

    body = {"agentview": _frame(0).tolist(), "wrist": _frame(1).tolist(), "instruction": "go"}
    body.update(change)
    body = {k: v for k, v in body.items() if v is not None}
    response = httpx.post(f"{server}/act", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
    assert response.status_code == status
    assert words in response.json()["error"]


def test_oversize_and_unauthorized_and_not_json(server):
    import httpx

    headers = {"Authorization": f"Bearer {TOKEN}"}
    big = {"agentview": "A" * (600 * 1024), "wrist": "", "instruction": "go"}
    assert httpx.post(f"{server}/act", json=big, headers=headers).status_code == 413
    assert httpx.post(f"{server}/act", json={"instruction": "go"}).status_code == 401
    assert httpx.post(f"{server}/act", content=b"{nope", headers=headers).status_code == 400
    missing = httpx.post(f"{server}/act", json={"instruction": "go"}, headers=headers)
    assert missing.status_code == 422 and "agentview" in missing.json()["error"]


def test_concurrent_requests_are_batched(server):
    from clap_lightning.serving.client import PolicyClient

    def one(seed: int) -> dict:
        with PolicyClient(server, token=TOKEN) as client:
            return client.act_with_details(_frame(seed), _frame(seed + 1), "put the bowl on the plate")

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(one, range(4)))
    assert all(np.asarray(a["actions"]).shape == (8, 7) for a in answers)
    assert max(a["timing"]["batch_size"] for a in answers) > 1


def test_a_policy_trained_with_the_robot_state_requires_it_in_each_request():
    from clap_lightning.serving.requests import RequestError, parse_request

    body = {"agentview": _frame(0).tolist(), "wrist": _frame(1).tolist(), "instruction": "go"}
    assert parse_request(body)[0].state is None
    with pytest.raises(RequestError, match="missing field 'state': .* robot state \\(8 numbers\\)"):
        parse_request(body, state_dim=8)
    with pytest.raises(RequestError, match="state: 7 numbers, the policy was trained on 8"):
        parse_request({**body, "state": [0.0] * 7}, state_dim=8)
    observation, _ = parse_request({**body, "state": [0.5] * 8}, state_dim=8)
    np.testing.assert_array_equal(observation.state, np.full(8, 0.5, np.float32))


def test_openapi_page_shows_the_act_schema_and_the_bearer_scheme(server):
    import httpx

    spec = httpx.get(f"{server}/openapi.json").json()
    act = spec["paths"]["/act"]["post"]
    request = act["requestBody"]["content"]["application/json"]["schema"]
    assert set(request["required"]) == {"agentview", "wrist", "instruction"}
    assert set(request["properties"]) == {"agentview", "wrist", "instruction", "state", "stream"}
    assert request["additionalProperties"] is False
    ok = act["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
    assert ok.endswith("/ActResponse") and {"401", "413", "422"} <= set(act["responses"])
    assert set(spec["components"]["schemas"]["ActResponse"]["properties"]) >= {
        "actions",
        "text",
        "status",
        "timing",
    }
    assert act["security"] == [{"HTTPBearer": []}]
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    assert httpx.get(f"{server}/docs").status_code == 200


def test_a_batch_mixing_frame_sizes_is_preprocessed_per_size():
    """Clients of one server send different camera sizes; one batch holds them all (it used to fail whole)."""
    import torch

    from clap_lightning.observation import Observation
    from tests.policy.test_decoding import _policy

    policy = _policy("vla0")
    small = Observation(_frame(0)[:16, :16], _frame(1)[:16, :16], "put the bowl on the plate")
    large = Observation(_frame(2), _frame(3), "put the bowl on the plate")
    mixed = policy.prompt_inputs([small, large, small])
    alone = [policy.prompt_inputs([o]) for o in (small, large, small)]
    assert mixed.keys() == alone[0].keys()
    for key, value in mixed.items():
        torch.testing.assert_close(value, torch.cat([a[key] for a in alone]), rtol=0, atol=0, msg=key)


def test_a_request_whose_client_went_away_never_reaches_the_model():
    """A cancelled ``submit`` (the HTTP client hung up before its answer) is dropped from the queue."""
    import asyncio
    import threading
    from types import SimpleNamespace

    from clap_lightning.serving.batching import BatchingQueue

    release, batches = threading.Event(), []

    class Blocking:
        last_stats = None

        def act_with_details(self, observations, streams):
            batches.append(list(observations))
            release.wait(timeout=30)
            parsed = [SimpleNamespace(status="ok", problems=[]) for _ in observations]
            return np.zeros((len(observations), 8, 7)), parsed, ["" for _ in observations]

    async def scenario():
        queue = BatchingQueue(Blocking(), max_batch=4)
        queue.start()
        first = asyncio.ensure_future(queue.submit("a", None))
        while not batches:  # "a" is in the model
            await asyncio.sleep(0.01)
        gone = asyncio.ensure_future(queue.submit("b", None))
        kept = asyncio.ensure_future(queue.submit("c", None))
        await asyncio.sleep(0.05)
        gone.cancel()
        release.set()
        answers = await asyncio.gather(first, kept)
        queue.stop()
        return answers

    answers = asyncio.run(scenario())
    assert batches == [["a"], ["c"]] and [a["timing"]["batch_size"] for a in answers] == [1, 1]
