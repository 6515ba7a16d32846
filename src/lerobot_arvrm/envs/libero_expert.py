"""A scripted LIBERO expert that reads the simulator's state: pick-and-place goals.

LIBERO's goals are BDDL predicates over objects and regions (``(In alphabet_soup_1
basket_1_contain_region)``, ``(On cream_cheese_1 plate_1)``). For each ``In``/``On`` predicate of the
goal, in the goal's order, the expert reads the object's and the target's positions from the
MuJoCo state and drives LeRobot's 7-D action (OSC delta end-effector pose, scaled by the
controller's 0.05 m per unit, and the gripper: -1 open, +1 closed) through: hover over the
object, descend, close, lift, carry over the target, lower, open, rise. The hand keeps its reset
orientation (a top-down grasp) and grasps an object at its centre, or ``GRASP_DEPTH`` below its
top where it is taller (the palm would land on a bottle's top before the fingers reach its
middle). Every height is relative to the objects, since LIBERO's scenes put the table at z = 0
(floor scenes) or at 0.41-0.90 m. These choices make tall and tightly placed objects work:
- the grasp point is fixed once the hand hovers over the object, so a nudged object is not chased;
- the descent is slow (``DESCEND_SPEED``), so the hand does not overshoot into a bottle's cap;
- a descent that stalls near the object (the palm resting on a top) closes where the hand stopped;
- the carry height keeps the held object's bottom ``CLEARANCE`` above the target's top (a
  basket's rim), and at least ``LIFT`` above the grasp;
- a region is targeted by the site LIBERO checks it with.
An elongated object (a flat box) is grasped across its width: the hand turns about the vertical
while it moves to hover, until its fingers close along the object's short axis (``ELONGATED``).
It lowers the object until its bottom is ``RELEASE_ABOVE`` over the target's base, or until the
lowering stalls past the target's top, and opens where the hand is. A predicate it
cannot handle (``Open``, ``TurnOn``, ...) is refused by name (``UnsupportedGoal``), so an uncovered
task is never collected silently.

It is a privileged expert: it sees object poses no policy sees, to make demonstrations. How often
it succeeds, per task over LIBERO's init states, and which tasks it does not cover:
``benchmarks/results/libero_expert/`` (``benchmarks/libero_expert_table.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Heights in metres, relative to the objects (LIBERO's scenes put the table top at z = 0 on the
# floor scenes and at 0.41-0.90 on the table scenes).
HOVER = 0.10  # above the object's top before descending
LIFT = 0.15  # the least the hand rises from the grasp before carrying
CLEARANCE = 0.05  # the held object's bottom above the target's top while carried
RELEASE_ABOVE = 0.03  # the held object's bottom above the target's base when the hand opens
# How far below an object's top a tall object is grasped: less than PALM_REACH, how far the fingers
# reach below the palm (measured: in the salad dressing's run at 3.5 cm the palm's collision geometry
# met the bottle's top with the grip site 3.3 cm below it).
GRASP_DEPTH = 0.025
PALM_REACH = 0.033
FINGER_FLOOR = 0.015  # the fingers stop at the table: never grasp lower than this above the object's bottom
REACHED = 0.01  # a waypoint is reached within this distance
# The descent to the grasp ends closer: a flat box (the butter, 1.7 cm) slips out of fingers that
# close 6 mm above their mark.
GRASP_REACHED = 0.004
DESCEND_SPEED = 0.4  # the largest downward action while descending to the grasp (of 1)
# Descending onto an object, or lowering one onto its target, the hand has stopped (the palm on a
# bottle's top, the object on the target) when it fell less than STALL_TRAVEL in STALL_STEPS steps
# near where it was going: it closes, or opens, there.
STALL_STEPS, STALL_TRAVEL, STALL_NEAR = 5, 0.002, 0.02
GRIPPER_STEPS = 12  # steps to close or open the gripper
# An object whose footprint is ELONGATED times longer than wide (the cream cheese box: 8.2 x 4.2 cm)
# is grasped across its width: the hand turns about the vertical while it moves to hover, until its
# fingers' closing axis is within TURN_REACHED of the object's short axis. The reset hand's fingers
# open to 7.8 cm, so along the box's length they land on its top and close on air.
ELONGATED = 1.3
TURN_REACHED = np.radians(4.0)
TURN_STEP = 0.5  # the controller's radians per unit of rotation action
# Along an elongated object's length the grasp may move off its centre, away from neighbours the
# hand would touch, keeping FINGER_MARGIN of the object beyond the grip point. HAND_GEOM: the Panda
# hand's collision box (the wide part above the fingers).
FINGER_MARGIN = 0.02
HAND_GEOM = "gripper0_hand_collision"
GAIN = 1.0  # proportional gain: action = GAIN * error / the controller's 0.05 m per unit
MOTION_STEP = 0.05
PREDICATES = ("in", "on")
# Raised whenever the expert's actions change: collections and the expert's success table record it,
# so a resumed collection never mixes two experts' episodes and old table cells are refused.
EXPERT_VERSION = 3


class UnsupportedGoal(ValueError):
    """A goal predicate the expert has no primitive for."""


@dataclass
class Waypoint:
    name: str
    height: str  # "hover", "grasp", "carry" or "release": which height (``PickPlaceExpert._height``)
    gripper: float  # -1 open, +1 closed
    over_place: bool = False  # over the target, else over the object (its grasp point once fixed)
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
    descent: list[float] = field(default_factory=list)  # the hand's heights while descending or lowering
    hold_at: np.ndarray | None = None  # where the next close or open happens
    across: np.ndarray | None = None  # the horizontal axis the fingers close along, fixed with the grasp point

    def reset(self, problem) -> None:
        self.steps, self.stage, self.waypoint, self.held, self.grasp = goal_steps(problem), 0, 0, 0, None
        self.descent, self.hold_at, self.across = [], None, None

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
        if point.hold_steps and self.hold_at is not None:
            goal = self.hold_at.copy()  # closing or opening where the descent or the lowering stopped
        else:
            if point.over_place:
                goal = _target(problem, place)[0]
            elif self.grasp is not None:
                goal = self.grasp.copy()
            else:
                goal = _position(problem, obj)
                goal[:2] = _grasp_xy(problem, obj, self._height(problem, "grasp", obj, place))
            goal[2] = self._height(problem, point.height, obj, place)
        error = goal - hand
        action[:3] = np.clip(GAIN * error / MOTION_STEP, -1.0, 1.0)
        if point.name == "descend":
            # Slowly, so the hand does not overshoot into a tall object's top.
            action[2] = max(action[2], -DESCEND_SPEED)
        turn = 0.0
        if point.name in ("hover over the object", "descend", "close"):
            across = self.across if self.grasp is not None else _short_axis(problem, obj)
            if across is not None:
                turn = _turn_to(_closing_axis(problem), across)
                action[5] = np.clip(GAIN * turn / TURN_STEP, -1.0, 1.0)
        action[6] = point.gripper
        reached = np.linalg.norm(error) < (GRASP_REACHED if point.name == "descend" else REACHED) and abs(turn) < TURN_REACHED
        if reached or self._stalled(problem, point, obj, place, hand) or (point.hold_steps and self.held):
            self.held += 1
            if self.held > point.hold_steps:
                if point.name == "hover over the object":
                    # The grasp point is fixed from here on: the hand does not chase an object it nudges.
                    self.grasp = np.array([goal[0], goal[1], self._height(problem, "grasp", obj, place)])
                    self.across = _short_axis(problem, obj)
                elif point.name == "descend":
                    # Where the hand stopped: on a tall object the palm may rest on its top above the goal.
                    self.grasp, self.hold_at = hand.copy(), hand.copy()
                    self.hang = hand[2] - _extent(problem, obj)[0]
                elif point.name == "lower":
                    self.hold_at = hand.copy()  # the object may have come to rest above the release height
                elif point.hold_steps:
                    self.hold_at = None
                self._advance()
        return action

    def _stalled(self, problem, point: Waypoint, obj: str, place: str, hand: np.ndarray) -> bool:
        """Descending or lowering, the hand has stopped near where it was going (``STALL_STEPS``)."""
        if point.name == "descend":
            near = hand[2] <= _extent(problem, obj)[1] + PALM_REACH + STALL_NEAR  # the palm can be on the top
        elif point.name == "lower":
            near = hand[2] - self.hang < _target(problem, place)[2] - STALL_NEAR / 2  # the object is past the rim
        else:
            return False
        self.descent.append(float(hand[2]))
        return near and len(self.descent) > STALL_STEPS and self.descent[-STALL_STEPS - 1] - hand[2] < STALL_TRAVEL

    def _height(self, problem, kind: str, obj: str, place: str) -> float:
        """The hand's height at a waypoint of kind ``kind``, for ``obj`` and its target ``place``."""
        if kind == "carry":
            # A lift off the grasp, and high enough that the held object's bottom clears the target's top.
            return max(self.grasp[2] + LIFT, _target(problem, place)[2] + CLEARANCE + self.hang)
        if kind == "release":
            return _target(problem, place)[1] + RELEASE_ABOVE + self.hang
        if self.grasp is not None:
            return self.grasp[2]
        bottom, top = _extent(problem, obj)
        if kind == "hover":
            return top + HOVER
        return max((bottom + top) / 2, top - GRASP_DEPTH, bottom + FINGER_FLOOR)

    def _advance(self) -> None:
        self.held, self.descent = 0, []
        self.waypoint += 1
        if self.waypoint == len(self.plan):
            self.waypoint, self.stage, self.grasp = 0, self.stage + 1, None


def _position(problem, name: str) -> np.ndarray:
    """World position of an object's body."""
    if name not in problem.obj_body_id:
        raise UnsupportedGoal(f"{name!r} is not an object of the scene")
    return problem.sim.data.body_xpos[problem.obj_body_id[name]].copy()


def _target(problem, name: str) -> tuple[np.ndarray, float, float]:
    """(position, base height, top height) of a goal's target: a region, by the site LIBERO checks
    it with (``basket_1_contain_region``: its box's centre, bottom and top), or an object, by its
    body's origin and its collision geometry's top (``On X plate_1``)."""
    model = problem.sim.model._model
    site = mujoco_id(model, "site", name)
    if site is not None:
        position = problem.sim.data.site_xpos[site].copy()
        half = float(model.site_size[site][2])
        return position, position[2] - half, position[2] + half
    position = _position(problem, name)
    return position, float(position[2]), _extent(problem, name)[1]


def _closing_axis(problem) -> np.ndarray:
    """The horizontal direction the gripper's fingers close along: the grip site's x axis
    (measured on the Panda of LIBERO's scenes: its fingers sit apart along it)."""
    axis = problem.sim.data.site_xmat[problem.robots[0].eef_site_id].reshape(3, 3)[:, 0].copy()
    axis[2] = 0.0
    return axis / max(np.linalg.norm(axis), 1e-9)


def _collision_geoms(model, body: int) -> list[int]:
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and (model.geom_contype[g] or model.geom_conaffinity[g])]


def _footprint(problem, name: str) -> tuple[np.ndarray, float, np.ndarray, float] | None:
    """(short axis, its half reach, long axis, its half reach) of an elongated object's footprint
    (its largest collision geom's bounding box, horizontal unit axes), or None where the footprint
    is about as wide as long (a can, a carton)."""
    model, data = problem.sim.model._model, problem.sim.data._data
    geoms = _collision_geoms(model, problem.obj_body_id[name])
    if not geoms:
        return None
    geom = max(geoms, key=lambda g: float(np.prod(model.geom_aabb[g, 3:])))
    rotation, half = data.geom_xmat[geom].reshape(3, 3), model.geom_aabb[geom, 3:]
    # the two box axes nearest the horizontal, with their horizontal reach
    flat = sorted(range(3), key=lambda i: abs(rotation[2, i]))[:2]
    short, long_ = sorted(flat, key=lambda i: half[i] * np.linalg.norm(rotation[:2, i]))
    (a, ra), (b, rb) = ((np.array([*rotation[:2, i], 0.0]), half[i] * np.linalg.norm(rotation[:2, i])) for i in (short, long_))
    if rb < ELONGATED * ra:
        return None
    return a / np.linalg.norm(a), float(ra), b / np.linalg.norm(b), float(rb)


def _short_axis(problem, name: str) -> np.ndarray | None:
    """The horizontal axis across an elongated object's footprint, or None (``_footprint``)."""
    footprint = _footprint(problem, name)
    return None if footprint is None else footprint[0]


def _grasp_xy(problem, name: str, grasp_height: float) -> np.ndarray:
    """Where over an object the hand grasps it: its centre, or, for an elongated object, the point
    along its length (keeping FINGER_MARGIN of it either side of the fingers) where the hand,
    turned to close across it, stays furthest from the other objects that reach above the hand's
    underside at the grasp (the cream cheese box beside the tomato sauce can)."""
    centre = _position(problem, name)[:2]
    footprint = _footprint(problem, name)
    if footprint is None:
        return centre
    across, _, along, length = footprint
    model, data = problem.sim.model._model, problem.sim.data._data
    hand_geom = mujoco_id(model, "geom", HAND_GEOM)
    if hand_geom is None:
        raise RuntimeError(f"the scene has no {HAND_GEOM!r} geom: the expert knows the Panda's hand only")
    site = problem.robots[0].eef_site_id
    # The hand's box in its own frame (closing axis, across it) and its underside above the grip site.
    hand_rot, hand_half = data.geom_xmat[hand_geom].reshape(3, 3), model.geom_aabb[hand_geom, 3:]
    site_rot = data.site_xmat[site].reshape(3, 3)
    half_closing = float(np.abs(site_rot[:, 0] @ hand_rot) @ hand_half)
    half_across = float(np.abs(site_rot[:, 1] @ hand_rot) @ hand_half)
    underside = data.geom_xpos[hand_geom][2] + hand_rot[2] @ model.geom_aabb[hand_geom, :3] - np.abs(hand_rot[2]) @ hand_half
    underside += grasp_height - data.site_xpos[site][2]
    corners = []  # of the other objects' collision boxes that reach above the hand's underside
    for other, body in problem.obj_body_id.items():
        if other == name:
            continue
        for g in _collision_geoms(model, body):
            rot, half = data.geom_xmat[g].reshape(3, 3), model.geom_aabb[g, 3:]
            centre_g = data.geom_xpos[g] + rot @ model.geom_aabb[g, :3]
            if centre_g[2] + np.abs(rot[2]) @ half < underside:
                continue
            signs = np.array([[x, y, 0.0] for x in (-1, 0, 1) for y in (-1, 0, 1)])
            corners += list(centre_g[:2] + (signs * (np.abs(rot) @ half))[:, :2])
    if not corners:
        return centre
    corners = np.array(corners)

    def clearance(offset: float) -> float:
        rel = corners - (centre + offset * along[:2])
        return float(np.min(np.maximum(np.abs(rel @ across[:2]) - half_closing, np.abs(rel @ along[:2]) - half_across)))

    reach = max(length - FINGER_MARGIN, 0.0)
    offsets = sorted(np.linspace(-reach, reach, 9), key=abs)
    best = max(offsets, key=lambda o: round(clearance(o), 3))  # ties: the offset nearest the centre
    return centre + best * along[:2]


def _turn_to(current: np.ndarray, wanted: np.ndarray) -> float:
    """The turn about the vertical (radians, counter-clockwise > 0) that brings the horizontal axis
    ``current`` onto ``wanted`` or its opposite, whichever is nearer (the fingers close alike)."""
    angle = np.arctan2(current[0] * wanted[1] - current[1] * wanted[0], current @ wanted)
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def mujoco_id(model, kind: str, name: str) -> int | None:
    import mujoco

    index = mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name)
    return None if index < 0 else index


def _extent(problem, name: str) -> tuple[float, float]:
    """(bottom, top) world height of an object's collision geoms (their bounding boxes)."""
    model, data = problem.sim.model._model, problem.sim.data._data
    bottoms, tops = [], []
    for geom in _collision_geoms(model, problem.obj_body_id[name]):
        center, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
        rotation = data.geom_xmat[geom].reshape(3, 3)
        z = data.geom_xpos[geom][2] + rotation[2] @ center
        reach = np.abs(rotation[2]) @ half
        bottoms.append(z - reach)
        tops.append(z + reach)
    if not tops:
        raise UnsupportedGoal(f"{name!r} has no collision geometry to grasp")
    return float(min(bottoms)), float(max(tops))
