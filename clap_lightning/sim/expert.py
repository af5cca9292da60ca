"""A scripted waypoint expert for LIBERO pick-and-place tasks, used to record demonstrations in the simulator.

It reads the task's BDDL goal (``(On obj target)`` / ``(In obj region)``) and the objects' collision geometry
once per episode, then drives the end effector through waypoints from the poses in each raw observation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from clap_lightning.policy.interface import StepPolicy

POSITION_UNIT = 0.05
"""Metres of translation per OSC_POSE action unit."""
ROTATION_UNIT = 0.5
"""Radians of rotation per OSC_POSE action unit."""
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0
"""LIBERO's raw gripper command: −1 opens, +1 closes."""
GRIPPER_SPAN = 0.07
"""Widest object extent across the fingers that is grasped whole; wider objects (bowls) are grasped at the rim."""


@dataclass
class PickPlaceTask:
    """What to pick and where to put it, with the geometry the waypoints need.

    Args:
        pick: observation name of the object to pick (``<pick>_pos`` / ``<pick>_quat`` keys).
        target: name of the object, fixture or region to place it on / in.
        relation: ``"on"`` or ``"in"`` (the BDDL goal predicate).
        pick_corners: N×3 corners of the pick object's collision boxes in its own body frame.
        target_corners: M×3 corners of the target's collision boxes in its body frame (``target_key`` given),
            or in the world frame (a static fixture or region).
        target_key: observation name whose ``_pos`` / ``_quat`` locate the target; None for static targets.
        target_point: world xy of a static region's centre (None: the centre of ``target_corners``).
        obstacles: per-geom collision-box corners (8 per geom) of everything else: ``(key, body-frame corners)``
            for objects located by ``<key>_pos`` / ``<key>_quat``, ``(None, world corners)`` for fixtures.
    """

    pick: str
    target: str
    relation: str
    pick_corners: np.ndarray
    target_corners: np.ndarray
    target_key: str | None = None
    target_point: np.ndarray | None = None
    obstacles: list[tuple[str | None, np.ndarray]] = field(default_factory=list)


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix of an ``x, y, z, w`` quaternion (robosuite's observation convention)."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_axis_angle(matrix: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (angles near π lose the sign, which waypoint control tolerates)."""
    angle = np.arccos(np.clip((np.trace(matrix) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([matrix[2, 1] - matrix[1, 2], matrix[0, 2] - matrix[2, 0], matrix[1, 0] - matrix[0, 1]])
    norm = np.linalg.norm(axis)
    return axis / norm * angle if norm > 1e-9 else np.zeros(3)


def _subtree(model, root: int) -> set[int]:
    bodies = {root}
    for body in range(root + 1, model.nbody):
        if model.body_parentid[body] in bodies:
            bodies.add(body)
    return bodies


def _collision_corners(sim, root_body: str, frame: str = "body") -> np.ndarray:
    """Corners of the collision-geom bounding boxes of a body subtree, in the root body's frame or the world."""
    model, data = sim.model, sim.data
    root = model.body_name2id(root_body)
    bodies = _subtree(model, root)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
    points = []
    for geom in range(model.ngeom):
        if model.geom_bodyid[geom] not in bodies:
            continue
        if model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
            continue  # visual-only mesh
        centre, half = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
        local = centre + half * signs
        points.append(data.geom_xpos[geom] + local @ data.geom_xmat[geom].reshape(3, 3).T)
    if not points:
        raise ValueError(f"body {root_body!r} has no collision geometry")
    world = np.concatenate(points)
    if frame == "world":
        return world
    rotation = data.body_xmat[root].reshape(3, 3)
    return (world - data.body_xpos[root]) @ rotation


def _obstacle_boxes(raw_obs: dict, obstacles: list[tuple[str | None, np.ndarray]]) -> np.ndarray:
    """Per-geom oriented collision boxes of the obstacles at the poses in ``raw_obs``, as G×8×3 world corners."""
    boxes = []
    for key, corners in obstacles:
        if key is not None:
            corners = raw_obs[f"{key}_pos"] + corners @ quat_to_matrix(raw_obs[f"{key}_quat"]).T
        boxes.append(corners.reshape(-1, 8, 3))
    return np.concatenate(boxes) if boxes else np.zeros((0, 8, 3))


def _horizontal_distance(point: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance in the horizontal plane from an xy point to each oriented box (G×8×3 corners; exact for boxes
    turned about the vertical only, which is how furniture and resting objects sit)."""
    centre = boxes.mean(1)
    # _collision_corners orders corners by sign (x, y, z) = binary 4, 2, 1: these are the half-axes.
    axes = (boxes[:, [4, 2, 1]] - boxes[:, [0, 0, 0]]) / 2
    half = np.linalg.norm(axes, axis=2)
    offset = np.concatenate([point - centre[:, :2], np.zeros((len(boxes), 1))], axis=1)
    along = np.abs(np.einsum("gkj,gj->gk", axes, offset)) / np.maximum(half, 1e-9)
    return np.linalg.norm(np.maximum(along - half, 0.0), axis=1)


def roomiest_rim_direction(pick: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The rim side of a wide object (world corners ``pick``) whose outer finger is farthest (horizontally)
    from the obstacle ``boxes`` at the fingers' height; +y (no turn of the gripper) wins ties."""
    lo, hi = pick.min(0), pick.max(0)
    centre, radius = (lo + hi)[:2] / 2, (hi - lo)[:2].max() / 2
    # Only geometry in the fingers' height range matters (the table below the fingertips does not).
    near = (boxes[:, :, 2].max(1) > hi[2] - 0.03) & (boxes[:, :, 2].min(1) < hi[2] + 0.06)
    boxes = boxes[near]
    best, best_room = np.array([0.0, 1.0]), -np.inf
    for angle in np.arange(8) * np.pi / 4 + np.pi / 2:
        direction = np.array([np.cos(angle), np.sin(angle)])
        finger = centre + direction * (radius + 0.015)
        room = _horizontal_distance(finger, boxes).min() if len(boxes) else np.inf
        if room > best_room + 1e-3:
            best, best_room = direction, room
    return best


def _robosuite_env(env):
    inner = getattr(env, "robosuite_env", None) or env
    return inner if hasattr(inner, "parsed_problem") else inner.env  # OffScreenRenderEnv wraps it


def pick_place_tasks(env) -> list[PickPlaceTask]:
    """The pick-and-place sub-tasks of a LIBERO env's BDDL goal, in goal order (a ``LiberoEnv`` or the raw env).

    Call it after ``reset``: fixtures are placed on every reset.

    Raises:
        ValueError: a goal predicate is not ``On`` / ``In`` between a movable object and a target (e.g.
            ``Open``, ``TurnOn``: the scripted expert cannot do those).
    """
    inner = _robosuite_env(env)
    goals = inner.parsed_problem["goal_state"]
    name = getattr(env, "task_name", inner.parsed_problem.get("problem_name"))
    unsupported = [g for g in goals if len(g) != 3 or g[0].lower() not in ("on", "in")]
    if not goals or unsupported:
        raise ValueError(
            f"task {name!r} is not pick-and-place only: the expert cannot do {unsupported or goals}"
        )
    sim = inner.sim
    fixtures = [
        (None, _collision_corners(sim, f.root_body, frame="world")) for f in inner.fixtures_dict.values()
    ]
    # A region ("basket_1_contain_region", "flat_stove_1_cook_region") belongs to the longest-named owner.
    owners = sorted({**inner.objects_dict, **inner.fixtures_dict}, key=len, reverse=True)
    tasks = []
    for relation, pick, target in ((g[0].lower(), g[1], g[2]) for g in goals):
        if pick not in inner.objects_dict:
            raise ValueError(
                f"task {name!r}: {pick!r} is not a movable object ({sorted(inner.objects_dict)})"
            )
        pick_corners = _collision_corners(sim, inner.objects_dict[pick].root_body)
        # Other objects move with their observed poses; fixtures are welded, so their reset pose holds.
        obstacles = [
            (other, _collision_corners(sim, obj.root_body))
            for other, obj in inner.objects_dict.items()
            if other != pick
        ] + fixtures
        owner = next((o for o in owners if target == o or target.startswith(f"{o}_")), None)
        common = {"pick": pick, "target": target, "relation": relation, "pick_corners": pick_corners}
        if owner is None and target in inner.object_sites_dict:
            # A region of the table / floor (the arena is no fixture): a flat spot at the site.
            site = np.array(sim.data.site_xpos[sim.model.site_name2id(target)])
            spot = site + np.array(
                [[i, j, 0.0] for i in (-0.01, 0.01) for j in (-0.01, 0.01) for _ in (0, 1)]
            )
            tasks.append(
                PickPlaceTask(**common, target_corners=spot, target_point=site[:2], obstacles=obstacles)
            )
            continue
        if owner is None:
            raise ValueError(f"task {name!r}: cannot locate the target {target!r} of the goal {goals}")
        if owner in inner.objects_dict:
            corners = _collision_corners(sim, inner.objects_dict[owner].root_body)
            tasks.append(
                PickPlaceTask(**common, target_corners=corners, target_key=owner, obstacles=obstacles)
            )
            continue
        corners = _collision_corners(sim, inner.fixtures_dict[owner].root_body, frame="world")
        point = None
        if target in inner.object_sites_dict:
            point = np.array(sim.data.site_xpos[sim.model.site_name2id(target)][:2])
        tasks.append(PickPlaceTask(**common, target_corners=corners, target_point=point, obstacles=obstacles))
    return tasks


@dataclass
class ScriptedExpert(StepPolicy):
    """Waypoint controller (a ``policy.interface.StepPolicy``): above the object, descend, grasp, lift, above the
    target, lower, release, retreat (then the next pick-and-place goal, if the task has several).

    Stateful per episode and independent of rendering: call :meth:`reset` with the env after each
    ``env.reset(episode)``, then :meth:`act` with each raw observation (the 10 protocol wait steps included or
    not: it starts from whatever pose it sees).

    Args:
        gain: proportional gain from position error to action (in action units per action unit of error).
        max_action: largest translation command per axis.
        rotation_gain: gain holding the initial gripper orientation.
        tolerance: position error (m) at which a waypoint counts as reached.
        clearance: height (m) above the tallest of pick object and target for moves between waypoints.
        grasp_steps: steps to wait with the gripper closing.
        release_steps: steps to wait with the gripper opening.
        waypoint_timeout: steps after which an unreached waypoint is skipped.
    """

    gain: float = 1.5
    max_action: float = 1.0
    rotation_gain: float = 1.0
    tolerance: float = 0.01
    clearance: float = 0.08
    grasp_steps: int = 12
    release_steps: int = 10
    waypoint_timeout: int = 60
    task: PickPlaceTask | None = field(default=None, init=False)
    tasks: list[PickPlaceTask] = field(default_factory=list, init=False)
    phase: str = field(default="idle", init=False)

    def reset(self, env_or_tasks, raw_obs: dict | None = None) -> None:
        """Start an episode: read the sub-tasks from a ``LiberoEnv`` (or raw LIBERO env) after its reset, or take
        :class:`PickPlaceTask` s (one or a list, done in order).

        Args:
            env_or_tasks: the env just reset, a ``PickPlaceTask`` or a list of them.
            raw_obs: the reset's raw observation (unused: the first ``act`` reads the poses).
        """
        if isinstance(env_or_tasks, PickPlaceTask):
            self.tasks = [env_or_tasks]
        elif isinstance(env_or_tasks, list | tuple):
            self.tasks = list(env_or_tasks)
        else:
            self.tasks = pick_place_tasks(env_or_tasks)
        self._orientation = None
        self._start(0)

    def _start(self, index: int) -> None:
        self.task = self.tasks[index]
        self._index = index
        self.phase = "above"
        self._steps_in_phase = 0
        self._grasp = None
        self._place = None
        self._yaw = 0.0
        self._rim = None

    # -- geometry from one observation -------------------------------------------------------------
    def _world_corners(self, raw_obs: dict, corners: np.ndarray, key: str | None) -> np.ndarray:
        if key is None:
            return corners
        rotation = quat_to_matrix(raw_obs[f"{key}_quat"])
        return raw_obs[f"{key}_pos"] + corners @ rotation.T

    def _plan(self, raw_obs: dict) -> None:
        """Grasp and place points from the current poses (called when the grasp starts and when carrying)."""
        task = self.task
        pick = self._world_corners(raw_obs, task.pick_corners, task.pick)
        low, high = pick.min(0), pick.max(0)
        centre = (low + high) / 2
        height = high[2] - low[2]
        grasp = centre.copy()
        self._yaw = 0.0
        if high[1] - low[1] > GRIPPER_SPAN:
            # Too wide to grasp whole (a bowl): take the rim on the roomiest side, fingers across the wall.
            if self._rim is None:  # chosen once: a side flipping mid-approach would be worse than either
                self._rim = roomiest_rim_direction(pick, _obstacle_boxes(raw_obs, task.obstacles))
            direction = self._rim
            radius = (high - low)[:2].max() / 2
            grasp[:2] = centre[:2] + direction * (radius - 0.02)
            grasp[2] = high[2] - 0.025
            # Fingers close along the gripper's y axis (world y at the start): turn it onto the rim direction.
            self._yaw = float(np.arctan2(-direction[0], direction[1]))
            self._yaw = (self._yaw + np.pi / 2) % np.pi - np.pi / 2
        else:
            grasp[2] = max(low[2] + 0.012, high[2] - min(0.03, height / 2))
        self._grasp = grasp
        self._grasp_offset = grasp - centre
        self._grasp_above_bottom = grasp[2] - low[2]
        self._update_place(raw_obs)

    def _update_place(self, raw_obs: dict) -> None:
        task = self.task
        target = self._world_corners(raw_obs, task.target_corners, task.target_key)
        centre = (target.min(0) + target.max(0)) / 2
        point = task.target_point if task.target_point is not None else centre[:2]
        top = target.max(0)[2]
        margin = 0.03 if task.relation == "on" else 0.05
        place = np.array([point[0], point[1], top + self._grasp_above_bottom + margin])
        place[:2] += self._grasp_offset[:2]
        self._place = place
        self._travel_z = max(self._grasp[2], place[2]) + self.clearance

    # -- control ----------------------------------------------------------------------------------
    def _move(self, eef: np.ndarray, target: np.ndarray, raw_obs: dict, gripper: float) -> np.ndarray:
        action = np.zeros(7)
        action[:3] = np.clip(self.gain * (target - eef) / POSITION_UNIT, -self.max_action, self.max_action)
        c, s = np.cos(self._yaw), np.sin(self._yaw)
        desired = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ self._orientation
        error = desired @ quat_to_matrix(raw_obs["robot0_eef_quat"]).T
        action[3:6] = np.clip(self.rotation_gain * matrix_to_axis_angle(error) / ROTATION_UNIT, -0.5, 0.5)
        action[6] = gripper
        return action

    def _next(self, phase: str) -> None:
        self.phase = phase
        self._steps_in_phase = 0

    def act(self, raw_obs: dict) -> np.ndarray:
        """The next 7-D action (OSC_POSE delta in action units, gripper −1 open / +1 close) for a raw observation."""
        if self.task is None:
            raise RuntimeError("ScriptedExpert.act called before reset(env)")
        eef = np.asarray(raw_obs["robot0_eef_pos"], dtype=np.float64)
        if self._orientation is None:
            self._orientation = quat_to_matrix(raw_obs["robot0_eef_quat"])
        if self._grasp is None:
            self._plan(raw_obs)
        self._steps_in_phase += 1
        timed_out = self._steps_in_phase > self.waypoint_timeout

        phase = PHASES.get(self.phase)
        if phase is None:  # done: hold still, gripper open
            return self._move(eef, eef, raw_obs, GRIPPER_OPEN)
        target = phase.target(self, raw_obs)
        if phase.steps is not None:
            finished = self._steps_in_phase >= getattr(self, phase.steps)
        else:
            reach = phase.reach if phase.reach_absolute else phase.reach * self.tolerance
            finished = bool(np.linalg.norm(target - eef) < reach) or timed_out
        if finished:
            self._finish(phase.name)
        return self._move(eef, target, raw_obs, phase.gripper)

    def _finish(self, name: str) -> None:
        """The phase after ``name``; after the last, the next pick-and-place goal or done."""
        order = list(PHASES)
        if name != order[-1]:
            self._next(order[order.index(name) + 1])
        elif self._index + 1 < len(self.tasks):
            self._start(self._index + 1)
        else:
            self._next("done")

    # -- the phases' targets (planning first where the poses may have moved) ------------------------------
    def _above_object(self, raw_obs: dict) -> np.ndarray:
        self._plan(raw_obs)  # the object may still be settling
        return np.array([*self._grasp[:2], max(self._travel_z, self._grasp[2] + 0.08)])

    def _at_grasp(self, raw_obs: dict) -> np.ndarray:
        return self._grasp

    def _lifted(self, raw_obs: dict) -> np.ndarray:
        return np.array([*self._grasp[:2], self._travel_z])

    def _above_target(self, raw_obs: dict) -> np.ndarray:
        self._update_place(raw_obs)
        return np.array([*self._place[:2], self._travel_z])

    def _at_place(self, raw_obs: dict) -> np.ndarray:
        return self._place

    def _retreated(self, raw_obs: dict) -> np.ndarray:
        return np.array([*self._place[:2], self._travel_z])


@dataclass(frozen=True)
class Phase:
    """One waypoint phase of :class:`ScriptedExpert`: where the end effector goes, with which gripper command,
    and when the phase ends: the target reached within ``reach`` (times the expert's ``tolerance``, or metres
    when ``reach_absolute``), or after the expert's ``steps`` attribute many steps."""

    name: str
    target: Callable[[ScriptedExpert, dict], np.ndarray]
    gripper: float
    reach: float = 1.0
    reach_absolute: bool = False
    steps: str | None = None


PHASES: dict[str, Phase] = {
    phase.name: phase
    for phase in (
        Phase("above", ScriptedExpert._above_object, GRIPPER_OPEN, reach=2.0),
        Phase("descend", ScriptedExpert._at_grasp, GRIPPER_OPEN, reach=0.006, reach_absolute=True),
        Phase("grasp", ScriptedExpert._at_grasp, GRIPPER_CLOSE, steps="grasp_steps"),
        Phase("lift", ScriptedExpert._lifted, GRIPPER_CLOSE, reach=2.0),
        Phase("carry", ScriptedExpert._above_target, GRIPPER_CLOSE, reach=1.5),
        Phase("lower", ScriptedExpert._at_place, GRIPPER_CLOSE),
        Phase("release", ScriptedExpert._at_place, GRIPPER_OPEN, steps="release_steps"),
        Phase("retreat", ScriptedExpert._retreated, GRIPPER_OPEN, reach=2.0),
    )
}
"""The expert's phases in order (the table its ``act`` walks)."""
