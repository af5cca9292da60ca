"""Inference: the chunk and step policy interfaces (``interface``), the trained `Policy` (``model``), its
constrained fast decoding (``decoding``) and the pass costs that size its drafts (``pass_costs``).

The names below are imported on first use, so ``clap_lightning.policy.interface`` (what the simulator's workers
import) stays as light as it is alone: ``from clap_lightning.policy import Policy`` loads the model's modules.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from clap_lightning.policy.decoding import ConstrainedDecoder, DecodeStats, greedy_generate
    from clap_lightning.policy.interface import ChunkPolicy, Details, StepPolicy, check_chunk_policy
    from clap_lightning.policy.model import Policy
    from clap_lightning.policy.pass_costs import PassCosts

_WHERE = {
    "Policy": "model",
    "ChunkPolicy": "interface",
    "StepPolicy": "interface",
    "Details": "interface",
    "check_chunk_policy": "interface",
    "ConstrainedDecoder": "decoding",
    "DecodeStats": "decoding",
    "greedy_generate": "decoding",
    "PassCosts": "pass_costs",
}

__all__ = [
    "ChunkPolicy",
    "ConstrainedDecoder",
    "DecodeStats",
    "Details",
    "PassCosts",
    "Policy",
    "StepPolicy",
    "check_chunk_policy",
    "greedy_generate",
]


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
