"""Open-loop check of a policy against recorded demonstrations: does it write their chunks?

Each query is a recorded step's frames (and robot state, for a policy whose prompt carries them); the decoded
chunk, in env units, is compared with the demo's next ``horizon`` actions. On the demos a model was trained on,
this tells memorising (error ≈ 0) from underfitting (error as large as on unseen demos), which teacher-forced
token accuracy does not: given the true integers before it, an integer is rarely far from the previous step's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from clap_lightning.data.source import EpisodeSource
    from clap_lightning.policy import Policy


def chunk_error(
    policy: Policy,
    source: EpisodeSource,
    episodes: list[int],
    stride: int = 16,
    max_queries: int | None = None,
) -> dict:
    """Mean absolute error between the decoded and the recorded chunks at every ``stride``-th step.

    Args:
        policy: the policy to query (one observation at a time, no stream drafts carried between queries).
        source: the demos (e.g. a ``LiberoHdf5Source``).
        episodes: the source's episode indices to query.
        stride: steps between queried frames of an episode (0, stride, 2·stride, ... while a whole chunk fits).
        max_queries: stop after this many queries (None: all).

    Returns:
        ``mean`` (over queries and the position dimensions 0–2), ``per_dim`` (each action dimension),
        ``per_query`` (position error of each query, in order) and ``queries``.
    """
    from clap_lightning.observation import Observation

    if stride < 1:
        raise ValueError(f"chunk_error: stride must be >= 1, got {stride}")
    infos = source.episodes()
    horizon = policy.horizon
    errors = []
    for episode in episodes:
        if not 0 <= episode < len(infos):
            raise ValueError(f"chunk_error: episode {episode} is not in the source ({len(infos)} episodes)")
        info = infos[episode]
        actions = source.actions(episode)
        states = source.states(episode) if policy.metadata.state_stats is not None else None
        for t in range(0, info.length - horizon + 1, stride):
            if max_queries is not None and len(errors) >= max_queries:
                break
            agentview, wrist = source.frames(episode, t)
            state = None if states is None else states[t]
            policy.reset()
            chunk = policy.act(Observation(agentview, wrist, info.instruction, state))
            errors.append(np.abs(chunk - actions[t : t + horizon]).mean(axis=0))
    if not errors:
        raise ValueError(f"chunk_error: no episode of {episodes} holds a whole {horizon}-step chunk")
    table = np.stack(errors)
    return {
        "mean": float(table[:, :3].mean()),
        "per_dim": table.mean(axis=0).tolist(),
        "per_query": table[:, :3].mean(axis=1).tolist(),
        "queries": len(errors),
    }
