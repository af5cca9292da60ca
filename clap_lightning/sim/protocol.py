"""The closed-loop evaluation protocol for LIBERO / LIBERO-PRO as explicit config, and the episodes it selects.

Defaults match the published openvla-oft / openpi / VLA-0 evaluation scripts; every field is recorded in
the results file so that two numbers are only compared when their protocols agree.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from clap_lightning.actions import HORIZON
from clap_lightning.policy.interface import ChunkPolicy
from clap_lightning.sim.instruction import TASK_LANGUAGE, check_convention
from clap_lightning.sim.suites import DEFAULT_SUITES, SUITES, Suite, check_init_states, check_task_ids

if TYPE_CHECKING:
    from clap_lightning.spec import PolicySpec

CAMERA_SIZE = 256
"""The published scripts' camera resolution: what a rollout renders for a policy that declares no camera size."""

Key = tuple[str, int, int]
"""An episode: ``(suite, task_id, init state)``; init state ``i`` with the ``i``-th placement of the seeded stream."""

NUM_WAIT_STEPS = 10
"""Steps of :data:`WAIT_ACTION` the standard protocol runs after ``set_init_state`` before the policy acts."""
WAIT_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
"""Do nothing with the gripper open: lets the objects settle after the init state is set."""
EPISODES_PER_TASK = 50
"""Init states every task of the standard protocol runs (0 .. 49): what a selection without a count runs."""


@dataclass
class RolloutProtocol:
    """How one closed-loop episode is run and judged. Episode ``i`` of a task starts from init state ``i`` and
    the ``i``-th fixture placement of the seeded stream (as in the standard sequential run), with upright
    frames handed to the policy.

    Args:
        seed: env seed (``env.seed``); it moves objects even with fixed init states, so it is protocol.
        num_wait_steps: steps of ``wait_action`` before the policy acts (objects settle).
        wait_action: the action sent during the wait steps (gripper open, no motion).
        max_steps: policy step limit for every suite; ``None`` takes each base suite's published limit
            (220 / 280 / 300 / 520, 400 for libero_90; PRO suites take their base suite's).
        action_horizon: steps of each predicted chunk that are executed open-loop before the policy is
            queried again; a policy must predict at least as many (``settle_protocol``). None (the published CLAP /
            VLA-0 protocol) executes the policy's whole chunk: its action format's horizon, read from the
            checkpoint (``actions.HORIZON`` for a policy that declares none).
        replan_steps: overrides ``action_horizon`` (e.g. 5 as in openpi); ``None`` uses ``action_horizon``.
        ensemble: temporal ensembling (VLA-0's LIBERO protocol): the policy is queried at every step and the
            executed action is the weighted mean of every chunk that covers the step, the newest with weight 1
            and each older one with this weight (VLA-0: 0.5). Every step is then rendered and queried (about
            ``action_horizon`` times the policy calls). ``None`` executes the chunks open-loop.
        snap_gripper: with ``ensemble``, the executed gripper command (a weighted mean of the chunks' commands,
            between −1 and +1 where they disagree) is snapped to +1 (close) when positive, else −1 (open), as
            VLA-0's LIBERO evaluation does after averaging; without ``ensemble`` it changes nothing.
        camera_size: square resolution of both camera frames; None takes the one the checkpoint's demos were
            recorded at (``DataMetadata.camera_size``; :data:`CAMERA_SIZE`, the published scripts' 256, when it
            declares none).
        hard_reset: a new simulation on every reset (LIBERO's default and the standard scripts') instead of
            reusing it (the fast reset, cheaper; both timed in docs/performance.md, "Targets"). The fast reset
            gives the same placements and first frames, but the contact solver's warm start differs in its last
            bits on some tasks (libero_object task 5: qpos 2e-16 apart after the wait steps), so it is not the
            protocol default.
        perturbation_seed: the seed of the generated LIBERO-PRO suites (``<suite>_env``, ``<suite>+env+swap``, ...):
            every random choice of the package's perturbators and each generated init state follow from it
            (``clap_lightning.sim.generated``); 28 is the seed the package's ``create_env`` documents. The
            precomputed suites do not read it.
        instruction: the text the policy is prompted with: ``task_language`` (the standard scripts'
            ``task.language``; the perturbed BDDL text for the LIBERO-PRO ``_lan`` / ``_task`` suites) or ``bddl``
            (the BDDL file's text everywhere). Must match the checkpoint's training data; None takes the
            convention the checkpoint declares (``task_language`` when it declares none).

    ``evaluate`` and ``LiberoRolloutCallback`` take it whole (``--protocol.camera_size 128``, or a
    ``protocol:`` mapping in YAML); the results file records every field.
    """

    seed: int = 7
    num_wait_steps: int = NUM_WAIT_STEPS
    wait_action: list[float] = field(default_factory=lambda: list(WAIT_ACTION))
    max_steps: int | None = None
    action_horizon: int | None = None
    replan_steps: int | None = None
    ensemble: float | None = None
    snap_gripper: bool = True
    camera_size: int | None = None
    hard_reset: bool = True
    perturbation_seed: int = 28
    instruction: str | None = None

    def __post_init__(self) -> None:
        if self.num_wait_steps < 0:
            raise ValueError(f"num_wait_steps must be >= 0, got {self.num_wait_steps}")
        if len(self.wait_action) != 7:
            raise ValueError(f"wait_action must have 7 entries, got {self.wait_action}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {self.max_steps}")
        if self.action_horizon is not None and self.action_horizon < 1:
            raise ValueError(f"action_horizon must be >= 1, got {self.action_horizon}")
        if self.replan_steps is not None and self.replan_steps < 1:
            raise ValueError(f"replan_steps must be >= 1 or None, got {self.replan_steps}")
        if self.ensemble is not None and self.ensemble < 0:
            raise ValueError(f"ensemble (the older chunks' weight) must be >= 0 or None, got {self.ensemble}")
        if self.camera_size is not None and self.camera_size < 8:
            raise ValueError(f"camera_size must be >= 8, got {self.camera_size}")
        if self.instruction is not None:
            check_convention(self.instruction, "protocol.instruction")
        self.wait_action = [float(a) for a in self.wait_action]

    @property
    def steps_per_query(self) -> int:
        """Chunk steps executed open-loop between two policy queries (1 with temporal ensembling; an unsettled
        ``action_horizon``: the format's default chunk)."""
        if self.ensemble is not None:
            return 1
        if self.replan_steps is not None:
            return self.replan_steps
        return self.action_horizon if self.action_horizon is not None else HORIZON

    def step_limit(self, suite: str) -> int:
        """Policy step limit of ``suite`` (wait steps not included)."""
        return self.max_steps if self.max_steps is not None else Suite.of(suite).step_limit

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class EpisodeSelection:
    """Which episodes run: the suites, their tasks and the init states of every task.

    A None field means every task of each suite, or every init state (0 .. 49, the comparable protocol),
    wherever the selection is used; a caller with a smaller default (the rollout callback) writes it out as a
    whole selection.

    Args:
        suites: suites to run, e.g. libero_spatial, libero_goal_swap (LIBERO-PRO: <suite>_lan/_object/_swap/_task);
            generated LIBERO-PRO suites: the environment dimension ``<suite>_env`` and combinations of env, swap,
            object and lan such as ``libero_goal+env+swap``, built on first use from
            ``protocol.perturbation_seed`` into the cache (``$CLAP_LIGHTNING_CACHE``, default
            ``~/.cache/clap_lightning``), each task checked once with the scripted expert and a still robot;
            the installed package's other suites with their files (``libero_spatial_with_mug``, ...).
        task_ids: task indices to run in every suite; None runs all.
        episodes_per_task: init states ``0 .. N - 1`` of every task; None: all 50, or ``init_states``.
        init_states: the init states of every task instead, a list (``[30, 31]``) or a range ``"30:50"``
            (30 .. 49; quoted in YAML, which reads a bare 30:50 as the number 1850); episode ``i`` is init state
            ``i`` with the ``i``-th placement of the seeded stream whichever others run. A results file is
            resumed only by a selection holding all its init states.

    ``evaluate`` and ``LiberoRolloutCallback`` take it whole (``--selection.suites '[libero_goal]'``, or a
    ``selection:`` mapping in YAML); it is checked against the suite table when it is made, before any env is
    built.
    """

    suites: list[str] = field(default_factory=lambda: list(DEFAULT_SUITES))
    task_ids: list[int] | None = None
    episodes_per_task: int | None = None
    init_states: list[int] | str | int | None = None

    def __post_init__(self) -> None:
        self.suites = list(self.suites)
        self.task_ids = None if self.task_ids is None else list(self.task_ids)
        validate_selection(self.suites, self.task_ids, self.selected_init_states())

    def selected_init_states(self) -> list[int]:
        """The init states every task runs (``select_init_states``)."""
        return select_init_states(self.init_states, self.episodes_per_task)

    def keys(self) -> list[Key]:
        """Every episode of the selection, grouped by task (``episode_keys``)."""
        return episode_keys(self.suites, self.task_ids, self.selected_init_states())


def settle_protocol(
    protocol: RolloutProtocol, policy: ChunkPolicy | PolicySpec | None = None
) -> RolloutProtocol:
    """The protocol ``policy`` is run under: the one place ``evaluate`` and the rollout callback settle it.

    The instruction convention is the protocol's when given, else the one the policy's training data declares
    (``policy.metadata.instruction``), else ``task_language``; a given one that differs from the declared one is
    refused (a policy with metadata but no declared convention passes with a warning). The camera size is the
    protocol's when given, else the one of the policy's demos (``policy.metadata.camera_size``), else
    :data:`CAMERA_SIZE`; the executed steps (``action_horizon``) the protocol's when given, else the policy's whole
    chunk (``policy.horizon``: its action format's), else ``actions.HORIZON``. A policy that predicts fewer steps
    than the protocol executes per query is refused.

    Args:
        protocol: the configured protocol.
        policy: what the policy declares: a loaded `ChunkPolicy` (its ``metadata`` None when it declares no
            training data), a checkpoint's ``PolicySpec`` (read before loading), or None for a policy that
            declares nothing (the scripted expert, a replay).
    """
    metadata = None if policy is None else policy.metadata
    declared = None if metadata is None else metadata.instruction
    if protocol.instruction is None:
        protocol = dataclasses.replace(protocol, instruction=declared or TASK_LANGUAGE)
    elif declared is not None and declared != protocol.instruction:
        raise ValueError(
            f"the checkpoint was trained on instructions following the {declared!r} convention but the evaluation "
            f"prompts with {protocol.instruction!r}; pass --protocol.instruction {declared} (or retrain)"
        )
    if metadata is not None and declared is None:
        warnings.warn(
            f"the checkpoint does not record the instruction convention it was trained with; evaluating with "
            f"--protocol.instruction {protocol.instruction}",
            stacklevel=1,  # one location: shown once, whether settled from the spec, the policy or both
        )
    horizon = None if policy is None else policy.horizon
    if protocol.action_horizon is None:
        protocol = dataclasses.replace(protocol, action_horizon=horizon or HORIZON)
    if protocol.camera_size is None:
        declared_size = None if metadata is None else metadata.camera_size
        protocol = dataclasses.replace(protocol, camera_size=declared_size or CAMERA_SIZE)
    if horizon is not None and horizon < protocol.steps_per_query:
        raise ValueError(
            f"the policy predicts {horizon} steps per query but the protocol executes "
            f"{protocol.steps_per_query}; lower --protocol.action_horizon / --protocol.replan_steps"
        )
    return protocol


def select_init_states(
    init_states: list[int] | str | int | None = None, episodes_per_task: int | None = None
) -> list[int]:
    """The init states a selection runs in every task: ``init_states`` (a list, or a range ``"start:stop"``:
    ``"30:50"`` is 30 .. 49), else ``0 .. episodes_per_task - 1``, else all: ``0 .. 49``. Episode ``i``
    starts from init state ``i`` (and the ``i``-th placement of the seeded stream), whichever others run.

    Raises:
        ValueError: both given, a malformed range, an empty list, duplicates, fewer than one episode, or one
            number (what YAML makes of an unquoted ``30:50``).
    """
    if init_states is not None and episodes_per_task is not None:
        raise ValueError(
            f"give init_states ({init_states!r}) or episodes_per_task ({episodes_per_task}), not both"
        )
    if init_states is None:
        count = EPISODES_PER_TASK if episodes_per_task is None else episodes_per_task
        if count < 1:
            raise ValueError(f"episodes_per_task must be >= 1 (init states 0 .. n - 1), got {count}")
        return list(range(count))
    if isinstance(init_states, int):  # the union admits int only to say this
        raise ValueError(
            f"init_states {init_states} is one number, not a range or a list: YAML reads an unquoted 30:50 as the "
            f"base-60 number 1850; quote the range (init_states: '30:50') or write a list ([{init_states}])"
        )
    if isinstance(init_states, str):
        start, colon, stop = init_states.partition(":")
        try:
            if not colon:
                raise ValueError
            selected = list(range(int(start), int(stop)))
        except ValueError:
            raise ValueError(
                f"init_states {init_states!r} is not a range 'start:stop' ('30:50' is 30 .. 49) or a list"
            ) from None
    else:
        selected = [int(i) for i in init_states]
    if not selected:
        raise ValueError(f"init_states {init_states!r} selects no init state")
    if len(set(selected)) != len(selected):
        raise ValueError(f"init_states has duplicates: {selected}")
    return selected


def validate_selection(suites: list[str], task_ids: list[int] | None, init_states: list[int]) -> None:
    """Fail before any env is built: unknown suites, out-of-range task ids or init states (the suite table's
    counts), duplicates, tasks of an installed suite that lack their files."""
    if not suites:
        raise ValueError("suites is empty; pick at least one of: " + ", ".join(SUITES))
    table = [Suite.of(name) for name in suites]
    if len(set(suites)) != len(suites):
        raise ValueError(f"suites has duplicates: {suites}")
    if not init_states or len(set(init_states)) != len(init_states):
        raise ValueError(f"init_states must be distinct and at least one, got {init_states}")
    for entry in table:
        check_init_states(entry.name, None, init_states, entry.init_states)
        check_task_ids(entry.name, task_ids or [], entry.num_tasks)
        entry.check_available(task_ids if task_ids is not None else range(entry.num_tasks))


def episode_keys(suites: list[str], task_ids: list[int] | None, init_states: list[int]) -> list[Key]:
    """All ``(suite, task_id, init state)`` of a selection, grouped by task (one env per task); the third entry
    is the episode: init state ``i`` with the ``i``-th placement of the seeded stream."""
    validate_selection(suites, task_ids, init_states)
    return [
        (suite, task_id, episode)
        for suite in suites
        for task_id in (task_ids if task_ids is not None else range(Suite.of(suite).num_tasks))
        for episode in init_states
    ]


def shard(keys: list, rank: int, world_size: int) -> list:
    """Rank ``r`` of ``W`` takes items ``r, r + W, ...`` (balanced across tasks and ranks)."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} out of range for world size {world_size}")
    return keys[rank::world_size]
