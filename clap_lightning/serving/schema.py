"""The HTTP API's request and response models (pydantic): what ``/docs`` and ``/openapi.json`` show.

``/act`` reads its body itself (streamed, with the size limit) and checks it with ``parse_request``, whose
messages name the culprit field; these models describe the same contract for the OpenAPI page and type the
responses.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Image = str | list[list[list[int]]]


class ActRequest(BaseModel):
    """One observation."""

    model_config = ConfigDict(extra="forbid")

    agentview: Image = Field(
        description="third-person camera, upright: a base64 PNG/JPEG (optionally a data URL) or an H×W×3 array "
        "of integers 0..255; sides 2..2048 px"
    )
    wrist: Image = Field(description="wrist camera, same encodings")
    instruction: str = Field(min_length=1, max_length=1000, description="the task instruction")
    state: list[float] | None = Field(
        default=None,
        description="robot state, required (with the trained length) when the policy was trained with it; "
        "LIBERO: eef position, eef axis-angle, two finger positions",
    )
    stream: str | None = Field(
        default=None,
        description="names the observation stream (e.g. the robot): fast decoding drafts from that stream's "
        "previous chunk",
    )


class Timing(BaseModel):
    queue_s: float = Field(description="seconds the request waited for the batching worker")
    inference_s: float = Field(description="seconds of the batch's forward passes")
    batch_size: int = Field(description="requests answered by the same batch")
    total_s: float = Field(description="seconds from receiving the request to answering it")


class Decoding(BaseModel):
    forward_passes: int
    generated_tokens: int


class ActResponse(BaseModel):
    """The action chunk, in env units, and how it was written."""

    actions: list[list[float]] = Field(description="horizon × action_dim actions (LIBERO: 8 × 7)")
    text: str = Field(description="what the model wrote (CLAP: think text, then the integers)")
    status: Literal["ok", "repaired", "failed"] = Field(
        description="parse result: ok, repaired (VLA-0's fallbacks applied, see problems) or failed (mid-range chunk)"
    )
    problems: list[str]
    timing: Timing
    decoding: Decoding | None = None


class ErrorResponse(BaseModel):
    error: str = Field(description="what is wrong, naming the field")


class Health(BaseModel):
    status: Literal["ok"]
    queued: int
    served: int


ERRORS = {
    400: {"model": ErrorResponse, "description": "the body is not valid JSON"},
    401: {"model": ErrorResponse, "description": "missing or wrong bearer token"},
    413: {"model": ErrorResponse, "description": "the body exceeds serve --max_body_mb"},
    422: {"model": ErrorResponse, "description": "a malformed field (named in the message)"},
    500: {"model": ErrorResponse, "description": "the policy failed"},
}
