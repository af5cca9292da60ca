"""Open-loop check of a policy against recorded demonstrations: does it write their chunks?

Each query is a recorded step's frames (and robot state, for a policy whose prompt carries them); the decoded
chunk, in env units, is compared with the demo's next ``horizon`` actions. On the demos a model was trained on,
this tells memorising (error ≈ 0) from underfitting (error as large as on unseen demos), which teacher-forced
token accuracy does not: given the true integers before it, an integer is rarely far from the previous step's.
On demos it never saw, ``mean_chunk_error`` is the reference: the error of the training demos' time-indexed
mean, which a policy that learned anything beyond that mean beats.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from clap_lightning.actions import HORIZON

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
    horizon = policy.horizon
    with_state = policy.metadata.state_stats is not None
    states: dict[int, np.ndarray] = {}

    def decoded(episode: int, info, t: int) -> np.ndarray:
        agentview, wrist = source.frames(episode, t)
        if with_state and episode not in states:
            states[episode] = source.states(episode)
        state = states[episode][t] if with_state else None
        policy.reset()
        return policy.act(Observation(agentview, wrist, info.instruction, state))

    return _compare("chunk_error", decoded, source, episodes, horizon, stride, max_queries)


def mean_chunk_error(
    demos: EpisodeSource,
    source: EpisodeSource,
    episodes: list[int],
    horizon: int = HORIZON,
    stride: int = 16,
) -> dict:
    """``chunk_error`` of the blind baseline: at step ``t`` the ``demos``' mean actions ``t .. t + horizon - 1``.

    The reference a policy's error off its training demos is read against: on demos it never saw, a policy
    that writes worse chunks than the time-indexed mean of its training demos (the sequence ``evaluate
    --policy replay`` executes) has learned less than that mean holds.

    Args:
        demos: the demos whose mean is taken, per instruction (e.g. the training demos).
        source: the demos compared against.
        episodes: the source's episode indices to compare.
        horizon: chunk length (the action format's default, which a policy's representation may change).
        stride: steps between compared chunks.

    Returns:
        As ``chunk_error``.
    """
    from clap_lightning.sim.replay import mean_action_sequences

    if stride < 1:
        raise ValueError(f"mean_chunk_error: stride must be >= 1, got {stride}")
    means = mean_action_sequences(demos)

    def mean_chunk(episode: int, info, t: int) -> np.ndarray:
        if info.instruction not in means:
            raise ValueError(
                f"mean_chunk_error: no demo has the instruction of episode {episode} ({info.instruction!r})"
            )
        mean = means[info.instruction]
        steps = np.minimum(np.arange(t, t + horizon), len(mean) - 1)  # the last action held, as replayed
        return mean[steps]

    return _compare("mean_chunk_error", mean_chunk, source, episodes, horizon, stride, None)


def _compare(name, chunk_at, source, episodes, horizon, stride, max_queries) -> dict:
    infos = source.episodes()
    for episode in episodes:
        if not 0 <= episode < len(infos):
            raise ValueError(f"{name}: episode {episode} is not in the source ({len(infos)} episodes)")
    errors = []
    for episode in episodes:
        info = infos[episode]
        actions = source.actions(episode)
        for t in range(0, info.length - horizon + 1, stride):
            if max_queries is not None and len(errors) >= max_queries:
                break
            errors.append(np.abs(chunk_at(episode, info, t) - actions[t : t + horizon]).mean(axis=0))
    if not errors:
        raise ValueError(f"{name}: no episode of {episodes} holds a whole {horizon}-step chunk")
    table = np.stack(errors)
    return {
        "mean": float(table[:, :3].mean()),
        "per_dim": table.mean(axis=0).tolist(),
        "per_query": table[:, :3].mean(axis=1).tolist(),
        "queries": len(errors),
    }
