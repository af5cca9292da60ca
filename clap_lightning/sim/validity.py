"""Before a generated LIBERO-PRO suite's number is trusted: build what a run needs (``generated``), then measure
once per task whether the scripted expert solves the variant and whether objects move by themselves.

``prepare_suites`` is what ``evaluate`` and the rollout callback call before any episode runs: for every
generated suite of the selection it builds the BDDL files and the init states the episodes need (once for all
workers and ranks, under the cache folder's lock) and, for each task not yet checked under this protocol, runs
the scripted expert on init states ``0 .. expert_episodes - 1`` (physics only) and a still robot: the wait
action for ``num_wait_steps`` and then ``STILL_STEPS`` more, during which no object of a settled scene moves.
LIBERO-PRO notes that replacing the environment makes objects move by themselves on some tables; a task whose
objects travel more than ``DRIFT_MM`` is marked. Both go into the cache beside the suite and into every results
file, where ``evaluate`` prints them beside the policy's success.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from clap_lightning.sim.generated import GeneratedSuite
from clap_lightning.sim.protocol import RolloutProtocol
from clap_lightning.sim.suites import Suite

EXPERT_EPISODES = 2
"""Init states (``0 .. n - 1``) the scripted expert runs per generated task."""
STILL_STEPS = 40
"""Steps of the wait action after the wait steps over which the still-robot drift is measured (2 s)."""
DRIFT_MM = 5.0
"""An object that travels farther (mm) during `STILL_STEPS` with a still robot moves by itself."""


def prepare_suites(
    keys: list[tuple[str, int, int]],
    protocol: RolloutProtocol,
    expert_episodes: int = EXPERT_EPISODES,
    cache_dir: str | Path | None = None,
    progress: bool = True,
) -> dict[str, dict]:
    """Build the generated suites among ``keys`` and check their tasks (see the module doc).

    Args:
        keys: the ``(suite, task_id, init state)`` to run; suites the package ships are left alone.
        protocol: the evaluation's protocol (its ``perturbation_seed`` picks the generated suite; its ``seed``,
            ``hard_reset`` and step limit the expert's episodes).
        expert_episodes: init states ``0 .. n - 1`` the scripted expert runs per task (0: no expert check).
        cache_dir: the cache root; None: ``generated.cache_root``.
        progress: print what is generated and measured.

    Returns:
        ``{suite: {"spec": ..., "tasks": {task_id: validity}}}`` for the generated suites (none: empty): the
        spec goes into the fingerprint, the validity into the results file.
    """
    if expert_episodes < 0:
        raise ValueError(f"expert_episodes must be >= 0, got {expert_episodes}")
    wanted: dict[str, dict[int, set[int]]] = {}
    for suite, task_id, init_state in keys:
        if Suite.of(suite).generated:
            wanted.setdefault(suite, {}).setdefault(task_id, set()).add(init_state)
    if not wanted:
        return {}
    from clap_lightning.sim.env import select_renderer

    select_renderer()
    prepared = {}
    for name, tasks in wanted.items():
        generated = GeneratedSuite(name, protocol.perturbation_seed, cache_dir)
        checks = {}
        for task_id, init_states in sorted(tasks.items()):
            built = generated.build([task_id], sorted(init_states | set(range(expert_episodes))))
            if progress and (built["bddl"] or built["init_states"]):
                print(
                    f"[generate] {name} (seed {generated.seed}): {built['bddl']} BDDL files, "
                    f"{built['init_states']} init states of task {task_id} -> {generated.folder}",
                    flush=True,
                )
            checks[task_id] = task_validity(generated, task_id, protocol, expert_episodes, progress)
        prepared[name] = {"spec": generated.spec, "tasks": checks}
    return prepared


def task_validity(
    generated: GeneratedSuite,
    task_id: int,
    protocol: RolloutProtocol,
    expert_episodes: int = EXPERT_EPISODES,
    progress: bool = True,
) -> dict:
    """The expert's success and the still-robot drift of one generated task, measured once per (env seed,
    hard reset, step limit, expert episodes) and kept in the cache (``validity/<task>.json``)."""
    task = generated.task(task_id)
    entry = generated.tasks()[task_id]
    condition = {
        "seed": protocol.seed,
        "hard_reset": protocol.hard_reset,
        "step_limit": Suite.of(generated.name).step_limit,
        "num_wait_steps": protocol.num_wait_steps,
        "expert_episodes": expert_episodes,
    }
    path = generated.folder / "validity" / f"{task.name}.json"
    with generated.lock():
        stored = json.loads(path.read_text()) if path.is_file() else []
        for record in stored:
            if record["condition"] == condition:
                return record
        record = {"task": task.name, "condition": condition, "unchanged_dimensions": entry["unchanged"]}
        record |= _expert(generated.name, task_id, protocol, expert_episodes)
        record |= _drift(generated.name, task_id, protocol)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".partial")
        partial.write_text(json.dumps([*stored, record], indent=1))
        os.replace(partial, path)
    if progress:
        print(f"[validity] {generated.name} task {task_id}: {describe(record)}", flush=True)
    return record


def describe(record: dict) -> str:
    """One line on a task's validity: the expert's success, the drift, the dimensions that changed nothing."""
    expert = record.get("expert")
    parts = []
    if expert is not None:
        solved = f"scripted expert {expert['successes']}/{expert['episodes']}"
        parts.append(solved if expert["successes"] else f"{solved}: the expert cannot solve this variant")
    parts.append(
        f"still-robot drift {record['drift_mm']:.1f} mm ({record['drift_object']})"
        + (": objects move by themselves" if record["objects_move"] else "")
    )
    if record.get("unchanged_dimensions"):
        parts.append(f"unchanged by {', '.join(record['unchanged_dimensions'])}")
    return "; ".join(parts)


def _expert(suite: str, task_id: int, protocol: RolloutProtocol, episodes: int) -> dict:
    """The scripted expert on init states ``0 .. episodes - 1`` of the task, in this process (no frames)."""
    if episodes == 0:
        return {"expert": None}
    from clap_lightning.sim.instruction import TASK_LANGUAGE
    from clap_lightning.sim.rollout import libero_env, scripted_expert
    from clap_lightning.sim.workers import run_episodes

    expert_protocol = RolloutProtocol(
        seed=protocol.seed,
        num_wait_steps=protocol.num_wait_steps,
        camera_size=32,  # the expert renders nothing
        hard_reset=protocol.hard_reset,
        perturbation_seed=protocol.perturbation_seed,
        instruction=protocol.instruction or TASK_LANGUAGE,
    )
    results = run_episodes(
        [(suite, task_id, i) for i in range(episodes)],
        expert_protocol,
        step_policy_factory=scripted_expert,
        num_workers=0,
        env_factory=libero_env,
    )
    errors = sorted({r.error for r in results if r.error})
    return {
        "expert": {
            "episodes": len(results),
            "successes": sum(r.success for r in results),
            "init_states": [r.episode for r in results],
            "success": [r.success for r in results],
            "errors": errors,
        }
    }


def _drift(suite: str, task_id: int, protocol: RolloutProtocol) -> dict:
    """The still-robot drift of init state 0 of the task (`still_drift`)."""
    from clap_lightning.sim.env import LiberoEnv

    env_protocol = RolloutProtocol(
        seed=protocol.seed, camera_size=32, hard_reset=protocol.hard_reset,
        perturbation_seed=protocol.perturbation_seed,
    )  # fmt: skip
    with LiberoEnv(suite, task_id, env_protocol) as env:
        return still_drift(env, protocol)


def still_drift(env, protocol: RolloutProtocol, init_state: int = 0) -> dict:
    """How far the objects of a `LiberoEnv` travel with a still robot: reset to ``init_state``, the wait steps,
    then `STILL_STEPS` more of the wait action, over which each free body's travel is measured (mm)."""
    env.reset(init_state, render=False)
    for _ in range(protocol.num_wait_steps):
        env.step(protocol.wait_action, render=False)
    names, before = object_positions(env)
    for _ in range(STILL_STEPS):
        env.step(protocol.wait_action, render=False)
    _, after = object_positions(env)
    travel = np.linalg.norm(after - before, axis=1) * 1000.0 if len(names) else np.zeros(0)
    worst = int(np.argmax(travel)) if len(travel) else None
    drift = float(travel[worst]) if worst is not None else 0.0
    return {
        "drift_mm": round(drift, 2),
        "drift_object": names[worst] if worst is not None else None,
        "objects_move": drift > DRIFT_MM,
        "still_steps": STILL_STEPS,
    }


def object_positions(env) -> tuple[list[str], np.ndarray]:
    """The world positions of every free-floating body (the task's movable objects) of a `LiberoEnv`."""
    sim = env.robosuite_env.sim
    model = sim.model
    names, rows = [], []
    for joint in range(model.njnt):
        if model.jnt_type[joint] == 0:  # mjJNT_FREE: the position is the joint's first three qpos entries
            address = model.jnt_qposadr[joint]
            names.append(model.body_id2name(model.jnt_bodyid[joint]))
            rows.append(np.array(sim.data.qpos[address : address + 3], dtype=np.float64))
    return names, np.array(rows).reshape(-1, 3)
