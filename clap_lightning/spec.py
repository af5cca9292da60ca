"""What a checkpoint is: the backbone and representation specs and the data's metadata, in one place.

``fit`` stores a ``PolicySpec`` in every Lightning checkpoint (under ``CHECKPOINT_KEY``), ``export`` writes it
into the folder's ``action_config.json``, the server reports it, and ``Policy`` is built from it. Nothing else
reads or writes these documents.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from clap_lightning.actions import ActionFormat, ActionStats
from clap_lightning.observation import ImagePreprocessing
from clap_lightning.template import ActionUnits

CHECKPOINT_KEY = "clap_lightning"
"""The Lightning checkpoint entry holding the spec (a JSON string)."""
NONFINITE_STEPS_KEY = f"{CHECKPOINT_KEY}_nonfinite_steps"
ACTION_CONFIG = "action_config.json"
"""The file of an exported folder holding the spec and what loading needs beyond the HF model."""
EXPORT_FORMAT_VERSION = 1


@dataclass(frozen=True)
class DataMetadata:
    """What a policy needs from its training data to act: statistics, units, image preprocessing, the camera size
    of its demos, the instruction convention of its texts (``task_language`` / ``bddl``; None when not declared)
    and, when the prompt carries the robot state, its statistics. The action format (chunk length, bins) is not
    here: it is the representation's, stored once in the spec's representation entry."""

    stats: ActionStats
    units: ActionUnits
    image: ImagePreprocessing
    instruction: str | None = field(default=None, kw_only=True)
    state_stats: ActionStats | None = field(default=None, kw_only=True)
    """Per-dimension min/max of the robot state when the prompt carries it (``data.state: true``), else None."""
    state_bins: int | None = field(default=None, kw_only=True)
    """Bins of each state dimension in the prompt (``data.state_bins``); None: the representation's ``num_bins``."""
    camera_size: int | None = field(default=None, kw_only=True)
    """Side of the demos' square camera frames (what a rollout renders unless its protocol says otherwise); None
    when the source does not say (frames of several sizes, not square) or the checkpoint predates the field."""

    def to_dict(self) -> dict:
        image = {k: v for k, v in asdict(self.image).items() if not k.startswith("_")}
        return {
            "stats": self.stats.to_dict(),
            "units": asdict(self.units),
            "image": image,
            "instruction": self.instruction,
            "state_stats": None if self.state_stats is None else self.state_stats.to_dict(),
            "state_bins": self.state_bins,
            "camera_size": self.camera_size,
        }

    @classmethod
    def from_dict(cls, data: dict) -> DataMetadata:
        image = dict(data["image"])
        # Checkpoints from before orientation moved into the sources: whatever the flag said, the model was
        # trained on upright frames (the flag turned LIBERO's upside-down ones upright), which sources give now.
        image.pop("rotate_180", None)
        # Written before the backend option existed: trained with kornia's ops (``torch`` is the default now).
        image.setdefault("backend", "kornia")
        # Older checkpoints also stored the horizon here, a copy of their representation's: it is read from there.
        return cls(
            ActionStats.from_dict(data["stats"]),
            ActionUnits(**data["units"]),
            ImagePreprocessing(**image),
            instruction=data.get("instruction"),
            state_stats=ActionStats.from_dict(data["state_stats"]) if data.get("state_stats") else None,
            state_bins=data.get("state_bins"),
            camera_size=data.get("camera_size"),
        )


@dataclass(frozen=True)
class PolicySpec:
    """A policy minus its weights: the plugin specs (``class_path`` + ``init_args``) and the data metadata."""

    backbone: dict
    representation: dict
    metadata: DataMetadata

    @classmethod
    def of(cls, backbone, representation, metadata: DataMetadata) -> PolicySpec:
        """The spec of live plugins."""
        from clap_lightning.plugins import spec

        return cls(spec(backbone), spec(representation), metadata)

    def to_dict(self) -> dict:
        return {
            "backbone": self.backbone,
            "representation": self.representation,
            "metadata": self.metadata.to_dict(),
        }

    def to_json(self, **options) -> str:
        return json.dumps(self.to_dict(), default=jsonable, **options)

    @classmethod
    def from_dict(cls, data: dict, where: str) -> PolicySpec:
        """Read a spec; a malformed one is refused naming ``where`` (the file) and what is wrong."""
        try:
            return cls(
                dict(data["backbone"]), dict(data["representation"]), DataMetadata.from_dict(data["metadata"])
            )
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{where}: invalid policy spec ({error!r})") from error

    def build_representation(self):
        from clap_lightning.plugins import instantiate

        return instantiate(self.representation)

    @property
    def action_format(self) -> ActionFormat:
        """The representation's action format (built from its entry: the one place a checkpoint stores it)."""
        return self.build_representation().action_format

    @property
    def horizon(self) -> int:
        """Steps of each chunk the policy predicts (its action format's)."""
        return self.action_format.horizon

    def build_backbone(self, pretrained: bool = False):
        """The backbone as trained (random weights unless ``pretrained``: the checkpoint's replace them)."""
        from clap_lightning.plugins import instantiate

        return instantiate(self.backbone, pretrained=pretrained)


def store_in_checkpoint(checkpoint: dict[str, Any], spec: PolicySpec) -> None:
    """Write the spec into a Lightning checkpoint dict (``on_save_checkpoint``)."""
    checkpoint[CHECKPOINT_KEY] = spec.to_json()


def spec_of_checkpoint(checkpoint: dict[str, Any], where: str) -> PolicySpec:
    """The spec stored in a loaded Lightning checkpoint dict."""
    if CHECKPOINT_KEY not in checkpoint:
        raise ValueError(f"{where}: not a clap_lightning checkpoint (no {CHECKPOINT_KEY!r} entry)")
    return PolicySpec.from_dict(json.loads(checkpoint[CHECKPOINT_KEY]), where)


def read_checkpoint(path: str | Path) -> tuple[PolicySpec, dict]:
    """(spec, the backbone's state dict) of a Lightning checkpoint written by ``fit``."""
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    checkpoint = load_checkpoint_file(file)
    spec = spec_of_checkpoint(checkpoint, str(path))
    prefix = "backbone."
    state = {k[len(prefix) :]: v for k, v in checkpoint["state_dict"].items() if k.startswith(prefix)}
    return spec, state


def read_spec(path: str | Path) -> PolicySpec:
    """The spec of a checkpoint file or an export folder, without reading the weights."""
    if Path(path).is_dir():
        return read_export_config(path)[0]
    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    checkpoint = load_checkpoint_file(path, mmap=True)
    return spec_of_checkpoint(checkpoint, str(path))


CHECKPOINT_REMEDY = "use another checkpoint, e.g. an earlier step's in its folder"


def check_checkpoint_file(path: str | Path) -> None:
    """Raise ``UnreadableFileError`` naming ``path`` when it is not a whole ``torch.save`` zip archive (a
    truncated copy loses the zip's central directory at its end); reads only the archive's directory."""
    import zipfile

    from clap_lightning.unreadable import UnreadableFileError

    try:
        with zipfile.ZipFile(path) as archive:
            archive.infolist()
    except (zipfile.BadZipFile, OSError, EOFError) as error:
        raise UnreadableFileError(path, "checkpoint", error, CHECKPOINT_REMEDY) from None


def load_checkpoint_file(path: str | Path, mmap: bool = False) -> dict[str, Any]:
    """``torch.load`` of a checkpoint file on the CPU; a truncated or corrupt file raises ``UnreadableFileError``
    naming it instead of torch's zip-reader traceback."""
    import pickle
    import zipfile

    import torch

    from clap_lightning.unreadable import UnreadableFileError

    check_checkpoint_file(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile) as error:
        raise UnreadableFileError(path, "checkpoint", error, CHECKPOINT_REMEDY) from None


DIGEST_SPAN = 2**20
"""Bytes read from each end of a weight file for its digest."""


def checkpoint_digest(path: str | Path) -> str:
    """What a checkpoint is, as 16 hex digits: sha256 over its spec and, per weight file, its size and its first
    and last MiB (an export folder: every file, by its name in the folder). The path is not part of it: a copy
    or a moved file keeps its digest, and another checkpoint written under the same path gets another.

    Hashing whole files would take tens of seconds for a multi-GB checkpoint at every ``evaluate``, ``export``
    and ``serve``; the ends suffice: the head holds the pickled dict (spec, training counters) and the first
    tensors, and the tail the zip's central directory, where ``torch.save`` records a CRC-32 of every tensor
    (and a per-save serialization id), so two checkpoints differing in any weight differ there.
    """
    import hashlib

    target = Path(path)
    digest = hashlib.sha256(read_spec(target).to_json(sort_keys=True).encode())
    files = sorted(p for p in target.iterdir() if p.is_file()) if target.is_dir() else [target]
    for file in files:
        size = file.stat().st_size
        digest.update(f"{file.name if target.is_dir() else ''}:{size}".encode())
        with file.open("rb") as handle:
            digest.update(handle.read(DIGEST_SPAN))
            if size > 2 * DIGEST_SPAN:
                handle.seek(-DIGEST_SPAN, 2)
            digest.update(handle.read())
    return digest.hexdigest()[:16]


def write_export_config(folder: Path, spec: PolicySpec, **extra) -> None:
    """Write an export's ``action_config.json``: the spec, the format version and ``extra`` fields."""
    config = {"format_version": EXPORT_FORMAT_VERSION, **spec.to_dict(), **extra}
    (folder / ACTION_CONFIG).write_text(json.dumps(config, indent=2, default=jsonable))


def read_export_config(folder: str | Path) -> tuple[PolicySpec, dict]:
    """(spec, the whole config) of a folder written by ``export``."""
    path = Path(folder) / ACTION_CONFIG
    if not path.is_file():
        raise FileNotFoundError(
            f"{folder}: no {ACTION_CONFIG} (not a folder written by `python -m clap_lightning export`)"
        )
    try:
        config = json.loads(path.read_text())
        version = config.get("format_version")
        if version != EXPORT_FORMAT_VERSION:
            raise ValueError(f"format_version {version!r}, this code reads {EXPORT_FORMAT_VERSION}")
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: invalid action config ({error})") from error
    return PolicySpec.from_dict(config, str(path)), config


def jsonable(value: Any) -> Any:
    """``json.dumps`` default for the dataclasses a plugin's arguments may hold (e.g. a LoRA config)."""
    if hasattr(value, "__dataclass_fields__"):
        return {k: v for k, v in asdict(value).items() if not k.startswith("_")}
    raise TypeError(f"cannot store {type(value).__name__} in a policy spec")
