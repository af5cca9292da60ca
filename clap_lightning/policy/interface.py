"""What the rollout, ``evaluate``, the training callback and the server ask of a policy: a chunk policy (camera
frames in, action chunks out) or a privileged step policy (the simulator's raw observation in, one action out)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Hashable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from clap_lightning.observation import Observation
    from clap_lightning.representations.base import ParsedChunk
    from clap_lightning.spec import DataMetadata

Details = tuple[np.ndarray, "list[ParsedChunk] | None", "list[str] | None"]
"""``act_with_details``'s answer: the chunks, and per row the parse report and the text the policy wrote (both
None for a policy that writes no text)."""


class ChunkPolicy(ABC):
    """A policy mapping a batch of observations to action chunks ``(B, horizon, 7)`` in env units.

    A subclass implements ``act``. The rollout and the server call ``act_with_details``, which also names each
    row's observation stream (the episode, the client) and returns what the policy wrote; its default here
    ignores the streams and reports no text. A policy that writes text, or drafts from a stream's previous
    output (`clap_lightning.policy.Policy`), overrides it.

    Attributes:
        horizon: steps of each predicted chunk; the protocol executes them all per query unless told otherwise, and
            never more.
        metadata: what the policy was trained on (``spec.DataMetadata``: its instruction convention, its demos'
            camera size, statistics); None for a policy that declares nothing (a test double, a hand-written
            controller).
    """

    horizon: int
    metadata: DataMetadata | None = None

    @abstractmethod
    def act(self, observations: Sequence[Observation]) -> np.ndarray:
        """Action chunks ``(B, horizon, 7)`` for a batch of observations.

        Args:
            observations: upright camera frames, instruction and (optional) robot state, one per row.
        """

    def act_with_details(
        self, observations: Sequence[Observation], streams: Sequence[Hashable] | None = None
    ) -> Details:
        """``(chunks, parsed, texts)`` for a batch: here ``act``'s chunks and no text (``None, None``).

        Args:
            observations: one per row, as for ``act``.
            streams: per row the id of the stream it comes from (a policy may draft from that stream's previous
                answer; this default ignores them); None: no streams named.
        """
        return self.act(observations), None, None


class StepPolicy(ABC):
    """A privileged policy that runs inside the worker beside its env (the scripted expert, a blind replay): one
    action per step from the raw observation (object poses), no camera frames needed."""

    @abstractmethod
    def reset(self, env: Any, raw_obs: dict) -> None:
        """Start an episode: read what the policy needs from the env just reset and its first raw observation.

        Args:
            env: the episode's env (``sim.rollout.EnvLike``).
            raw_obs: the env's raw observation after the reset.
        """

    @abstractmethod
    def act(self, raw_obs: dict) -> np.ndarray:
        """The next action (7-D, env units) from the env's raw observation.

        Args:
            raw_obs: the env's raw observation of this step.
        """


def check_chunk_policy(policy: object, where: str) -> ChunkPolicy:
    """``policy`` when it is a `ChunkPolicy`, else a ``TypeError`` naming ``where`` it came from.

    Args:
        policy: what a factory, a loader or a module's ``as_policy`` returned.
        where: who passed it (e.g. ``"evaluate --policy_factory"``), for the message.
    """
    if not isinstance(policy, ChunkPolicy):
        raise TypeError(
            f"{where}: {type(policy).__name__} is not a clap_lightning.policy.interface.ChunkPolicy; subclass it "
            "and implement act(observations) -> (B, horizon, 7) chunks (act_with_details has a default)"
        )
    return policy
