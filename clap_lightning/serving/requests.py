"""What a policy request is: its fields decoded and checked, with an error naming the culprit field.

Shared by the HTTP server (``POST /act``) and openpi's websocket protocol.
"""

import base64
import binascii
import io

import numpy as np

MAX_IMAGE_SIDE = 2048


class RequestError(ValueError):
    """A client error: the HTTP status and a message naming the culprit field."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def decode_image(value, name: str) -> np.ndarray:
    """A request image → H×W×3 uint8: a base64 PNG/JPEG string (optionally a data URL) or a nested array."""
    if isinstance(value, str):
        text = value.split(",", 1)[1] if value.startswith("data:") else value
        try:
            raw = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError) as error:
            raise RequestError(422, f"{name}: not valid base64 ({error})") from error
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(io.BytesIO(raw)) as image:
                if max(image.size) > MAX_IMAGE_SIDE:
                    raise RequestError(
                        422, f"{name}: {image.size[0]}x{image.size[1]} exceeds {MAX_IMAGE_SIDE} px"
                    )
                array = np.asarray(image.convert("RGB"))
        except (UnidentifiedImageError, OSError) as error:
            raise RequestError(422, f"{name}: not a PNG or JPEG image ({error})") from error
    elif isinstance(value, list):
        try:
            array = np.asarray(value)
        except ValueError as error:
            raise RequestError(422, f"{name}: ragged nested array ({error})") from error
        if array.dtype.kind not in "iuf" or array.size == 0:
            raise RequestError(422, f"{name}: the nested array must hold numbers 0..255")
        if array.ndim == 3 and (array.min() < 0 or array.max() > 255 or not np.all(np.mod(array, 1) == 0)):
            raise RequestError(422, f"{name}: array values must be integers in 0..255")
        array = array.astype(np.uint8)
    else:
        raise RequestError(
            422,
            f"{name}: expected a base64 PNG/JPEG string or an H×W×3 nested array, got {type(value).__name__}",
        )
    check_image_shape(array, name)
    return array


def check_image_shape(array: np.ndarray, name: str, accepted: str = "H×W×3") -> None:
    """RequestError naming ``name`` unless ``array`` is H×W×3 with sides in 2..MAX_IMAGE_SIDE."""
    if array.ndim != 3 or array.shape[-1] != 3:
        raise RequestError(422, f"{name}: image shape {list(array.shape)} is not {accepted}")
    if max(array.shape[:2]) > MAX_IMAGE_SIDE or min(array.shape[:2]) < 2:
        raise RequestError(
            422, f"{name}: image side must be 2..{MAX_IMAGE_SIDE} px, got {list(array.shape[:2])}"
        )


def check_instruction(instruction, name: str) -> str:
    """The instruction, or RequestError naming ``name`` when it is not a non-empty string of ≤ 1000 characters."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise RequestError(422, f"{name}: must be a non-empty string")
    if len(instruction) > 1000:
        raise RequestError(422, f"{name}: longer than 1000 characters")
    return instruction


def parse_request(body: dict, state_dim: int | None = None):
    """A request body → (Observation, stream); RequestError naming the field on anything malformed.

    ``state_dim``: the policy's prompt carries a robot state of this many numbers (``data.state: true``), so
    ``state`` is required and must have that length.
    """
    from clap_lightning.observation import Observation

    if not isinstance(body, dict):
        raise RequestError(422, "the body must be a JSON object")
    for key in ("agentview", "wrist", "instruction"):
        if key not in body:
            raise RequestError(422, f"missing field {key!r} (required: agentview, wrist, instruction)")
    instruction = check_instruction(body["instruction"], "instruction")
    state = body.get("state")
    if state is not None:
        try:
            state = np.asarray(state, dtype=np.float32)
        except (TypeError, ValueError) as error:
            raise RequestError(422, f"state: must be a list of numbers ({error})") from error
        if state.ndim != 1 or not np.isfinite(state).all():
            raise RequestError(
                422, f"state: must be a flat list of finite numbers, got shape {list(state.shape)}"
            )
    if state_dim is not None:
        if state is None:
            raise RequestError(
                422,
                f"missing field 'state': this policy was trained with the robot state ({state_dim} numbers)",
            )
        if len(state) != state_dim:
            raise RequestError(422, f"state: {len(state)} numbers, the policy was trained on {state_dim}")
    stream = body.get("stream")
    if stream is not None and not isinstance(stream, str):
        raise RequestError(422, "stream: must be a string naming the observation stream (e.g. the robot)")
    unknown = sorted(set(body) - {"agentview", "wrist", "instruction", "state", "stream"})
    if unknown:
        raise RequestError(
            422, f"unknown fields {unknown} (allowed: agentview, wrist, instruction, state, stream)"
        )
    observation = Observation(
        decode_image(body["agentview"], "agentview"), decode_image(body["wrist"], "wrist"), instruction, state
    )
    return observation, stream
