"""A scripted LIBERO expert that reads the simulator's state: pick-and-place goals.

LIBERO's goals are BDDL predicates over objects and regions (``(In alphabet_soup_1
basket_1_contain_region)``, ``(On cream_cheese_1 plate_1)``). For each ``In``/``On`` predicate of the
goal, in the goal's order, the expert reads the object's and the target's positions from the
MuJoCo state and drives LeRobot's 7-D action (OSC delta end-effector pose, scaled by the
controller's 0.05 m per unit, and the gripper: -1 open, +1 closed) through: hover over the
object, descend, close, lift, carry over the target, lower, open, rise. The hand keeps its reset
orientation (a top-down grasp) and grasps an object at its centre, or ``GRASP_DEPTH`` below its
top where it is taller (the palm would land on a bottle's top before the fingers reach its
middle). Four choices make tall and tightly placed objects work:
- the grasp point is fixed once the hand hovers over the object, so a nudged object is not chased;
- the descent is slow (``DESCEND_SPEED``), so the hand does not overshoot into a bottle's cap;
- a descent that stalls (the palm resting on a top) closes where the hand stopped;
- the carry height keeps the held object's bottom ``CLEARANCE`` above the target's top (a
  basket's rim).
It lowers the object until its bottom is ``RELEASE_ABOVE`` over the target's base. A predicate it
cannot handle (``Open``, ``TurnOn``, ...) is refused by name (``UnsupportedGoal``), so an uncovered
task is never collected silently.

It is a privileged expert: it sees object poses no policy sees, to make demonstrations. How often
it succeeds, per task over LIBERO's init states, and which tasks it does not cover:
``benchmarks/results/libero_expert/`` (``benchmarks/libero_expert_table.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Heights in metres, in the frame of LIBERO's scene (the table top near z = 0).
HOVER = 0.10  # above the object's top before descending
CARRY_Z = 0.25  # lift to this height before carrying (the hand's, not the object's)
RELEASE_ABOVE = 0.03  # the held object's bottom above the target's base when the hand opens
CLEARANCE = 0.05  # the held object's bottom above the target's top while carried
# How far below an object's top a tall object is grasped: less than the 3.3 cm the fingers reach
# below the palm (measured: in the salad dressing's run at 3.5 cm the palm's collision geometry
# met the bottle's top with the grip site 3.3 cm below it).
GRASP_DEPTH = 0.025
GRASP_MIN_Z = 0.015  # the fingers stop at the table: never command the grasp lower than this
REACHED = 0.01  # a waypoint is reached within this distance
DESCEND_SPEED = 0.4  # the largest downward action while descending to the grasp (of 1)
# Descending, the hand has stopped (on an object's top) when it fell less than STALL_TRAVEL in
# STALL_STEPS steps: it closes there.
STALL_STEPS, STALL_TRAVEL = 5, 0.002
GRIPPER_STEPS = 12  # steps to close or open the gripper
GAIN = 1.0  # proportional gain: action = GAIN * error / the controller's 0.05 m per unit
MOTION_STEP = 0.05
PREDICATES = ("in", "on")


class UnsupportedGoal(ValueError):
    """A goal predicate the expert has no primitive for."""


@dataclass
class Waypoint:
    name: str
    height: str  # "hover", "grasp", "carry" or "release": which height (``PickPlaceExpert._height``)
    gripper: float  # -1 open, +1 closed
    over_place: bool = False  # over the target, else over the object (its grasp point once grasped)
    hold_steps: int = 0  # steps to stay once reached (gripper closing or opening)


def pick_and_place_waypoints() -> list[Waypoint]:
    return [
        Waypoint("hover over the object", "hover", -1.0),
        Waypoint("descend", "grasp", -1.0),
        Waypoint("close", "grasp", 1.0, hold_steps=GRIPPER_STEPS),
        Waypoint("lift", "carry", 1.0),
        Waypoint("carry over the target", "carry", 1.0, over_place=True),
        Waypoint("lower", "release", 1.0, over_place=True),
        Waypoint("open", "release", -1.0, over_place=True, hold_steps=GRIPPER_STEPS),
        Waypoint("rise", "carry", -1.0, over_place=True),
    ]


def goal_steps(problem) -> list[tuple[str, str]]:
    """(object, target) of every goal predicate of a LIBERO problem env, in the goal's order;
    raises ``UnsupportedGoal``."""
    return _pick_and_place_steps(problem.parsed_problem["goal_state"])


def goal_steps_of_bddl(path: str) -> list[tuple[str, str]]:
    """``goal_steps`` of a task's BDDL file, read without building its scene."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    return _pick_and_place_steps(robosuite_parse_problem(path)["goal_state"])


def _pick_and_place_steps(goal: list[list[str]]) -> list[tuple[str, str]]:
    steps = []
    for predicate in goal:
        if predicate[0].lower() not in PREDICATES or len(predicate) != 3:
            raise UnsupportedGoal(
                f"goal predicate {predicate}: the scripted expert handles {PREDICATES} of an object and a target only"
            )
        steps.append((predicate[1], predicate[2]))
    return steps


@dataclass
class PickPlaceExpert:
    """One episode's expert: ``act(problem)`` gives the next 7-D action (call ``reset`` first)."""

    steps: list[tuple[str, str]] = field(default_factory=list)
    stage: int = 0
    waypoint: int = 0
    held: int = 0
    plan: list[Waypoint] = field(default_factory=pick_and_place_waypoints)
    grasp: np.ndarray | None = None  # the grasp point, fixed once the hand hovers over the object
    hang: float = 0.0  # the grasped object's bottom below the hand
    descent: list[float] = field(default_factory=list)  # the hand's heights while descending

    def reset(self, problem) -> None:
        self.steps, self.stage, self.waypoint, self.held, self.grasp = goal_steps(problem), 0, 0, 0, None
        self.descent = []

    @property
    def done(self) -> bool:
        return self.stage >= len(self.steps)

    @property
    def phase(self) -> str:
        return "done" if self.done else f"{self.steps[self.stage][0]}: {self.plan[self.waypoint].name}"

    def act(self, problem) -> np.ndarray:
        action = np.zeros(7, dtype=np.float32)
        if self.done:
            action[6] = -1.0
            return action
        obj, place = self.steps[self.stage]
        point = self.plan[self.waypoint]
        hand = problem.sim.data.site_xpos[problem.robots[0].eef_site_id].copy()
        if point.over_place:
            goal = _position(problem, place)
        elif self.grasp is not None:
            goal = self.grasp.copy()
        else:
            goal = _position(problem, obj)
        goal[2] = self._height(problem, point.height, obj, goal[2], place)
        error = goal - hand
        action[:3] = np.clip(GAIN * error / MOTION_STEP, -1.0, 1.0)
        descending = point.name == "descend"
        if descending:
            # Slowly, so the hand does not overshoot into a tall object's top.
            action[2] = max(action[2], -DESCEND_SPEED)
            self.descent.append(float(hand[2]))
        action[6] = point.gripper
        stalled = descending and len(self.descent) > STALL_STEPS and self.descent[-STALL_STEPS - 1] - hand[2] < STALL_TRAVEL
        if np.linalg.norm(error) < REACHED or stalled or (point.hold_steps and self.held):
            self.held += 1
            if self.held > point.hold_steps:
                if point.name == "hover over the object":
                    # The grasp point is fixed from here on: the hand does not chase an object it nudges.
                    grasp_z = self._height(problem, "grasp", obj, goal[2])
                    self.grasp = np.array([goal[0], goal[1], grasp_z])
                elif descending:
                    # Where the hand stopped: on a tall object the palm may rest on its top above the goal.
                    self.grasp = hand.copy()
                    self.hang = hand[2] - _extent(problem, obj)[0]
                self._advance()
        return action

    def _height(self, problem, kind: str, obj: str, base_z: float, place: str | None = None) -> float:
        """The hand's height at a waypoint of kind ``kind`` (``base_z``: the followed position's)."""
        if kind == "carry":
            # High enough that the held object's bottom clears the target's top (a basket's rim).
            return max(CARRY_Z, _extent(problem, _body_of(problem, place))[1] + CLEARANCE + self.hang)
        if kind == "release":
            return base_z + RELEASE_ABOVE + self.hang
        if self.grasp is not None and kind != "hover":
            return self.grasp[2]
        bottom, top = _extent(problem, obj)
        if kind == "hover":
            return top + HOVER
        return max(min((bottom + top) / 2, top - GRASP_DEPTH), GRASP_MIN_Z)

    def _advance(self) -> None:
        self.held, self.descent = 0, []
        self.waypoint += 1
        if self.waypoint == len(self.plan):
            self.waypoint, self.stage, self.grasp = 0, self.stage + 1, None


def _body_of(problem, name: str) -> str:
    """The object body of ``name``: itself, or the object a region (``basket_1_contain_region``) belongs to."""
    if name in problem.obj_body_id:
        return name
    state = problem.object_states_dict[name]
    if hasattr(state, "parent_name") and state.parent_name in problem.obj_body_id:
        return state.parent_name
    raise UnsupportedGoal(f"no position for {name!r}: neither an object body nor a region of one")


def _position(problem, name: str) -> np.ndarray:
    """World position of an object's body, or of the body a region belongs to."""
    return problem.sim.data.body_xpos[problem.obj_body_id[_body_of(problem, name)]].copy()


def _extent(problem, name: str) -> tuple[float, float]:
    """(bottom, top) world height of an object's collision geoms (their bounding boxes)."""
    model, data = problem.sim.model._model, problem.sim.data._data
    body = problem.obj_body_id[name]
    bottoms, tops = [], []
    for geom in range(model.ngeom):
        if model.geom_bodyid[geom] != body or model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
            continue
        center, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
        rotation = data.geom_xmat[geom].reshape(3, 3)
        z = data.geom_xpos[geom][2] + rotation[2] @ center
        reach = np.abs(rotation[2]) @ half
        bottoms.append(z - reach)
        tops.append(z + reach)
    if not tops:
        raise UnsupportedGoal(f"{name!r} has no collision geometry to grasp")
    return float(min(bottoms)), float(max(tops))
