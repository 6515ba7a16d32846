"""Table-top scenes, scripted hand actions and their narrations, drawn per video from a seed.

A video (:class:`VideoSpec`, drawn by :func:`draw_video_spec`) shows one task's scene on a table,
seen from a head-mounted camera, and a sequence of narrated actions. Each :class:`Action` moves one
part of the scene (a cube, a drawer, a dial, ...) along a scripted path while one hand holds it:

==============  ==========================================================================
phase           what the acting hand does
==============  ==========================================================================
approach        from its rest pose to a pre-contact pose near the part; fingers open
reach-in        to the contact pose; fingers close into the action's grip
manipulate      attached to the part: the wrist follows the part's frame as the part moves
release         fingers open, the hand backs off from where the part now is
retreat         back to the rest pose; fingers relax
==============  ==========================================================================

Parts move kinematically (their joints are set, nothing is simulated), so the hand and the
object stay exactly in contact and every frame is a pure function of time.

Tasks follow Meta-World MT10 (``reach``, ``push``, ``pick-place``, ``door-open``,
``drawer-open``, ``drawer-close``, ``button-press-topdown``, ``peg-insert-side``,
``window-open``, ``window-close``) plus ``dial-turn`` and ``plate-slide``, and LIBERO's
``basket-place`` (a grocery into a basket) and ``basket-place-two`` (two, one after the other,
as libero_10 asks; :func:`libero_corpus_task` maps a LIBERO goal onto them). A task's video
alternates its action with the action that undoes it (open, close, open, ...), each narrated with
its own words; each action records the Meta-World task its motion performs (``Action.performs``:
a drawer video's closing performs ``drawer-close``), which the corpus's metadata keeps as ground
truth.
What varies per video (from the seed): which hand acts and whether the other one rests in view
or stays out of it, object colours and positions, table and wall looks, lighting, skin tone,
sleeves, camera height and field of view, head motion, timing and the narration's words.
"""

from __future__ import annotations

import functools
import math
import uuid
from dataclasses import dataclass

import numpy as np

from .hand import SKIN_TONES, hand_xml

__all__ = [
    "ACTIONS_PER_VIDEO",
    "GRIP_POINTS",
    "LIBERO_TASKS",
    "METAWORLD_TASKS",
    "MT10_TASKS",
    "TASKS",
    "TASK_GROUPS",
    "Action",
    "Appearance",
    "VideoSpec",
    "draw_video_spec",
    "hand_rotation",
    "is_dropped_narration",
    "libero_corpus_task",
    "libero_motion",
    "resolve_tasks",
    "scene_xml",
]

#: Meta-World MT10, in Meta-World's order, under the corpus's names (no ``-v3``).
MT10_TASKS = (
    "reach",
    "push",
    "pick-place",
    "door-open",
    "drawer-open",
    "drawer-close",
    "button-press-topdown",
    "peg-insert-side",
    "window-open",
    "window-close",
)
#: The Meta-World tasks: MT10 plus dial-turn and plate-slide (MT50), the ``metaworld`` group.
METAWORLD_TASKS = (*MT10_TASKS, "dial-turn", "plate-slide")
#: LIBERO's motions, the ``libero`` group: a grocery put into a basket (libero_object), and two
#: put in one after the other (libero_10's "put both ... in the basket"); :func:`libero_corpus_task`.
LIBERO_TASKS = ("basket-place", "basket-place-two")
#: Every task the generator knows. New tasks go at the end: a video's seed stream and its dropped
#: narrations depend on the index.
TASKS = (*METAWORLD_TASKS, *LIBERO_TASKS)
TASK_GROUPS = {"all": TASKS, "metaworld": METAWORLD_TASKS, "mt10": MT10_TASKS, "libero": LIBERO_TASKS}
ACTIONS_PER_VIDEO = 3

# Object colours narrations name ("the red cube"). Nothing orange/brown: those hues are skin's.
NAMED_COLOURS = {
    "red": (0.80, 0.10, 0.10),
    "blue": (0.12, 0.28, 0.80),
    "green": (0.12, 0.58, 0.22),
    "yellow": (0.92, 0.82, 0.12),
    "purple": (0.50, 0.22, 0.70),
    "white": (0.92, 0.92, 0.92),
    "black": (0.08, 0.08, 0.08),
    "cyan": (0.10, 0.70, 0.80),
}
# Furniture colours (cabinets, frames, bases): unnamed in narrations.
FURNITURE_COLOURS = (
    (0.92, 0.92, 0.90),
    (0.55, 0.57, 0.60),
    (0.18, 0.19, 0.21),
    (0.25, 0.40, 0.62),
    (0.30, 0.50, 0.40),
)
# (MuJoCo builtin texture, colour 1, colour 2): plain, tablecloth checks, a gradient.
TABLE_LOOKS = (
    ("flat", (0.45, 0.50, 0.58), (0.45, 0.50, 0.58)),
    ("checker", (0.86, 0.86, 0.88), (0.55, 0.60, 0.70)),
    ("flat", (0.22, 0.25, 0.30), (0.22, 0.25, 0.30)),
    ("flat", (0.20, 0.42, 0.30), (0.20, 0.42, 0.30)),
    ("checker", (0.20, 0.30, 0.50), (0.85, 0.85, 0.90)),
    ("flat", (0.86, 0.87, 0.86), (0.86, 0.87, 0.86)),
    ("gradient", (0.52, 0.56, 0.62), (0.30, 0.34, 0.40)),
)
WALL_COLOURS = ((0.72, 0.74, 0.78), (0.55, 0.62, 0.55), (0.82, 0.84, 0.86), (0.40, 0.45, 0.55))
SLEEVE_COLOURS = (
    (0.12, 0.18, 0.35),
    (0.35, 0.35, 0.38),
    (0.06, 0.06, 0.07),
    (0.15, 0.32, 0.22),
    (0.45, 0.10, 0.14),
    (0.55, 0.65, 0.80),
    (0.85, 0.85, 0.85),
)

# Where the person is (metres; the right side, the left is mirrored in x). Table: surface z = 0,
# near edge y = -0.25; the person sits at -y, looking toward +y and down.
HEAD = np.array([0.0, -0.28, 0.40])  # the camera, before per-video jitter
LOOK_AT = np.array([0.0, 0.05, 0.0])
SHOULDER = np.array([0.18, -0.33, 0.20])
ELBOW_HINT = np.array([0.6, -0.2, -1.0])  # elbows bend outward and down
ELBOW = np.array([0.22, -0.32, 0.05])  # where a relaxed forearm points from (hand headings)
REST = np.array([0.14, -0.07, 0.085])  # the acting hand between actions
RESTING_ON_TABLE = np.array([0.15, -0.03, 0.035])  # the idle hand, in view
OUT_OF_VIEW = np.array([0.24, -0.36, -0.12])  # a hand in the lap, below the camera's view

# Phase durations of an action (seconds, before the per-video speed factor).
APPROACH_S, REACH_IN_S, RELEASE_S, RETREAT_S = 0.75, 0.35, 0.30, 0.65


def resolve_tasks(tasks: str) -> list[str]:
    """A comma list of groups (:data:`TASK_GROUPS`) and task names (``-v3`` suffixes allowed) ->
    task names."""
    names: list[str] = []
    choices = f"choose from {', '.join(TASK_GROUPS)} or {', '.join(TASKS)}"
    for item in (t.strip() for t in tasks.split(",")):
        if not item:
            continue
        for name in TASK_GROUPS.get(item.lower()) or (item.lower().removesuffix("-v3"),):
            if name not in TASKS:
                raise ValueError(f"unknown task {item!r}; {choices}")
            if name not in names:
                names.append(name)
    if not names:
        raise ValueError(f"no tasks in {tasks!r}; {choices}")
    return names


def libero_motion(target: str) -> str | None:
    """The corpus motion (:attr:`Action.performs`) of putting an object at the LIBERO goal target
    ``target`` (a BDDL region or object name: ``basket_1_contain_region``, ``plate_1``), or None
    where the corpus has no such motion."""
    if target.startswith("basket"):
        return "basket-place"
    if target.startswith("plate"):
        return "pick-place"  # a block onto a plate, tray or mat: the same reach, lift and set down
    return None


def libero_corpus_task(steps: list[tuple[str, str]]) -> str | None:
    """The corpus task whose videos do a LIBERO task's goal steps in their order, or None.

    ``steps``: ``(object, target)`` per goal predicate, as ``envs.libero_expert.goal_steps_of_bddl``
    reads them. One grocery into the basket is ``basket-place``, two are ``basket-place-two``.
    """
    motions = tuple(libero_motion(target) for _, target in steps)
    return {("basket-place",): "basket-place", ("basket-place", "basket-place"): "basket-place-two",
            ("pick-place",): "pick-place"}.get(motions)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# geometry helpers


def _f(*values) -> str:
    flat = np.concatenate([np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in values])
    return " ".join(f"{x:.4f}" for x in flat)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def hand_rotation(side_sign: int, heading: float, pitch: float, roll: float) -> np.ndarray:
    """World rotation of a hand (columns: the hand frame's axes, see :mod:`.hand`).

    Args:
        side_sign: +1 right hand, -1 left hand.
        heading: where the fingers point in the table plane, radians from +y toward -x.
        pitch: fingers tilted down (< 0) or up (> 0).
        roll: about the forearm axis, > 0 turns the thumb up (either hand).
    """
    return _rot_z(heading) @ _rot_x(pitch) @ _rot_y(side_sign * roll)


def heading_toward(side_sign: int, target: np.ndarray) -> float:
    """The heading of a forearm pointing from the elbow at ``target`` (a natural reach)."""
    elbow = ELBOW * [side_sign, 1, 1]
    d = np.asarray(target) - elbow
    return math.atan2(-d[0], d[1])


# ---------------------------------------------------------------------------------------------
# what a video is made of


@dataclass(frozen=True)
class Appearance:
    """Looks of a video: table, wall, light, skin and sleeves, camera."""

    table_builtin: str
    table_rgb1: tuple
    table_rgb2: tuple
    wall_rgb: tuple
    light_dir: tuple
    light_diffuse: float
    ambient: float
    headlight: float
    skin_rgb: tuple
    sleeve_rgb: tuple
    fovy_deg: float
    head_pos: tuple


@dataclass(frozen=True)
class Action:
    """One narrated action: a hand holds ``part`` with ``grip`` while ``joint`` follows ``path``.

    Attributes:
        name: what happens ("open", "place", ...), for logs and tests.
        performs: the Meta-World task (MT50 name, no ``-v3``) whose motion this is: a drawer video's
            "close" performs ``drawer-close`` whichever task the video is of; a motion no task
            performs has a name of its own (``dial-turn-back``); LIBERO's motions are named by
            :func:`libero_motion` (``basket-place``, undone by ``basket-take-out``). The corpus
            records it per action, so retrieval can be scored at the level of the action, not
            only the scene.
        part: the body the hand holds; its frame carries the hand while the joint moves.
        joint: the joint the action moves, or None (the hand only touches the part).
        path: keyframes ``((s, value), ...)`` of the joint over the manipulation, ``s`` from 0
            to 1; the value is a position ``(3,)`` for a free joint (orientation unchanged), a
            scalar for a slide or hinge. Segments are eased (smoothstep).
        grip: a :data:`~.hand.POSES` name; the grip point (:data:`GRIP_POINTS`) meets ``contact``.
        contact: where the hand holds the part, in the part's frame at the action's start.
        approach: where the hand comes from and goes back to, an offset from the contact pose
            in the part's frame.
        pitch, roll: the hand's orientation at contact (:func:`hand_rotation`).
        heading_gain: how much the hand turns toward the part from the straight-ahead
            direction (1: along the forearm, 0: straight ahead, for handles facing the person).
        duration_s: how long the manipulation takes.
        texts: narration texts (without "#C C "), synonyms, any of which describes it.
    """

    name: str
    performs: str
    part: str
    joint: str | None
    path: tuple
    grip: str
    contact: tuple
    approach: tuple
    pitch: float
    roll: float
    heading_gain: float
    duration_s: float
    texts: tuple[str, ...]


#: The grip point of each grip (a :data:`~.hand.POSES` name), where the held thing sits: the
#: mean of some keypoints plus an offset in the hand frame.
GRIP_POINTS = {
    "grasp": ((4, 8, 12), (0.0, 0.0, 0.0)),  # thumb, index, middle tips around the centre
    "pinch": ((4, 8), (0.0, 0.0, 0.0)),  # between thumb and index tips
    "press": ((8,), (0.0, 0.0, 0.0)),  # the index fingertip
    "hook": ((6, 7, 10, 11), (0.0, 0.0, 0.0)),  # inside the curl of index and middle fingers
    "relaxed": ((8, 12), (0.0, 0.0, 0.0)),  # index and middle fingertips
    "palm": ((0, 5, 9, 13, 17), (0.0, 0.0, -0.014)),  # the middle of the palm's surface
}


@dataclass(frozen=True)
class VideoSpec:
    """Everything about one video that the seed decides; rendering it is deterministic.

    Attributes:
        video_uid: Ego4D-style UUID string, unique per (seed, task, variant).
        task, variant: which task, and which of its variants.
        acting: the hand that acts, ``"left"`` or ``"right"``.
        idle_hand: the other hand ``"resting"`` on the table in view, or ``"away"`` (out of view).
        start_away: the acting hand starts out of view and comes in for the first action.
        appearance: looks.
        scene_assets, scene_bodies: MJCF of the task's objects.
        initial: initial joint values of the objects, ``{joint: value}``.
        actions: the actions, in order.
        timeline: per action ``(t_start, t_contact, t_release, t_end)`` in seconds.
        narration_times: per action, the narration's timestamp (seconds).
        narrations: per pass (``narration_pass_1``, ``_2``), per action ``(timestamp, raw text)``.
        duration_s: video length.
        motion_seed: seed of the head jitter and idle motion.
    """

    video_uid: str
    task: str
    variant: int
    acting: str
    idle_hand: str
    start_away: bool
    appearance: Appearance
    scene_assets: str
    scene_bodies: str
    initial: dict
    actions: tuple[Action, ...]
    timeline: tuple[tuple[float, float, float, float], ...]
    narration_times: tuple[float, ...]
    narrations: dict[str, list[tuple[float, str]]]
    duration_s: float
    motion_seed: int

    @property
    def side_sign(self) -> int:
        return 1 if self.acting == "right" else -1

    def num_frames(self, fps: float) -> int:
        """Frames at ``i / fps`` for ``i = 0, 1, ...`` while within ``duration_s``."""
        return math.floor(self.duration_s * fps) + 1


# ---------------------------------------------------------------------------------------------
# objects: each builder returns (assets, bodies, initial joint values, actions)


def _material(name: str, rgb, *, specular=0.25, alpha=1.0) -> str:
    return f'<material name="{name}" rgba="{_f(rgb)} {alpha:.2f}" specular="{specular}"/>'


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _colours(rng: np.random.Generator, n: int) -> list[str]:
    return [str(c) for c in rng.choice(list(NAMED_COLOURS), size=n, replace=False)]


def _jitter(rng: np.random.Generator, scale: float) -> float:
    return float(rng.uniform(-scale, scale))


def _cycle(first: Action, second: Action | None, n: int) -> list[Action]:
    return [first if second is None or i % 2 == 0 else second for i in range(n)]


def _build_pick_place(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    noun = _pick(rng, ("cube", "block"))
    target = _pick(rng, ("plate", "tray", "mat"))
    cube = np.array([s * 0.10 + _jitter(rng, 0.03), 0.05 + _jitter(rng, 0.03), 0.025])
    goal_xy = np.array([s * -0.05 + _jitter(rng, 0.03), 0.14 + _jitter(rng, 0.03)])
    target_top = 0.006
    goal = np.array([*goal_xy, target_top + 0.025])
    target_geom = (
        f'<geom type="cylinder" size="0.065 0.003" pos="{_f(goal_xy, 0.003)}" material="target"/>'
        if target == "plate"
        else f'<geom type="box" size="0.07 0.06 0.003" pos="{_f(goal_xy, 0.003)}" material="target"/>'
    )
    assets = [
        _material("cube", NAMED_COLOURS[colour]),
        _material("target", _pick(rng, FURNITURE_COLOURS), specular=0.1),
    ]
    bodies = [
        (
            f'<body name="cube" pos="{_f(cube)}"><freejoint name="cube"/>'
            '<geom type="box" size="0.025 0.025 0.025" material="cube"/></body>'
        ),
        target_geom,
    ]
    lift = np.array([0.0, 0.0, 0.08])
    common = {
        "part": "cube",
        "joint": "cube",
        "grip": "grasp",
        "contact": (0.0, 0.0, 0.0),
        "approach": (0.0, -0.03, 0.07),
        "pitch": 0.15,
        "roll": 0.25,
        "heading_gain": 0.8,
        "duration_s": 1.5,
    }
    place = Action(
        name="place",
        performs="pick-place",
        path=((0.0, cube), (0.3, cube + lift), (0.75, goal + lift), (1.0, goal)),
        texts=(
            f"picks up the {colour} {noun}",
            f"places the {colour} {noun} on the {target}",
            f"puts the {colour} {noun} on the {target}",
            f"moves the {colour} {noun} onto the {target}",
        ),
        **common,
    )
    put_back = Action(
        name="put_back",
        performs="pick-place",
        path=((0.0, goal), (0.25, goal + lift), (0.7, cube + lift), (1.0, cube)),
        texts=(
            f"moves the {colour} {noun} back",
            f"puts the {colour} {noun} back on the table",
            f"takes the {colour} {noun} off the {target}",
        ),
        **common,
    )
    return assets, bodies, {"cube": cube}, _cycle(place, put_back, n)


def _build_push(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    noun = _pick(rng, ("puck", "disc"))
    puck = np.array([s * 0.07 + _jitter(rng, 0.03), -0.01 + _jitter(rng, 0.02), 0.012])
    far = puck + [0.0, 0.13, 0.0]
    assets = [_material("puck", NAMED_COLOURS[colour])]
    bodies = [
        (
            f'<body name="puck" pos="{_f(puck)}"><freejoint name="puck"/>'
            '<geom type="cylinder" size="0.03 0.012" material="puck"/></body>'
        )
    ]
    push = Action(
        name="push",
        performs="push",
        part="puck",
        joint="puck",
        path=((0.0, puck), (1.0, far)),
        grip="relaxed",
        contact=(0.0, -0.036, 0.012),
        approach=(0.0, -0.05, 0.04),
        pitch=0.05,
        roll=0.15,
        heading_gain=0.3,
        duration_s=1.3,
        texts=(
            f"pushes the {colour} {noun}",
            f"pushes the {colour} {noun} forward",
            f"slides the {colour} {noun} across the table",
            f"pushes the {colour} {noun} away",
        ),
    )
    pull = Action(
        name="pull_back",
        performs="push-back",
        part="puck",
        joint="puck",
        path=((0.0, far), (1.0, puck)),
        grip="hook",
        contact=(0.0, 0.034, 0.018),
        approach=(0.0, 0.0, 0.07),
        pitch=0.1,
        roll=0.1,
        heading_gain=0.3,
        duration_s=1.3,
        texts=(f"pulls the {colour} {noun} back", f"drags the {colour} {noun} back"),
    )
    return assets, bodies, {"puck": puck}, _cycle(push, pull, n)


def _build_reach(rng, s, n, start_open):
    colours = _colours(rng, 3)
    noun = _pick(rng, ("ball", "sphere"))
    spots = [(s * 0.13, 0.02), (s * 0.02, 0.12), (s * -0.10, 0.05)]
    assets, bodies, actions = [], [], []
    for i, (colour, (x, y)) in enumerate(zip(colours, spots, strict=True)):
        pos = np.array([x + _jitter(rng, 0.025), y + _jitter(rng, 0.025), 0.02])
        assets.append(_material(f"ball{i}", NAMED_COLOURS[colour]))
        bodies.append(
            f'<body name="ball{i}" pos="{_f(pos)}">'
            f'<geom type="sphere" size="0.02" material="ball{i}"/></body>'
        )
        actions.append(
            Action(
                name=f"reach{i}",
                performs="reach",
                part=f"ball{i}",
                joint=None,
                path=(),
                grip="press",
                contact=(0.0, -0.008, 0.027),
                approach=(0.0, -0.04, 0.06),
                pitch=0.0,
                roll=0.15,
                heading_gain=0.8,
                duration_s=0.6,
                texts=(
                    f"reaches for the {colour} {noun}",
                    f"touches the {colour} {noun}",
                    f"reaches out to the {colour} {noun}",
                    f"taps the {colour} {noun}",
                ),
            )
        )
    order = rng.permutation(len(actions))
    return assets, bodies, {}, [actions[order[i % len(order)]] for i in range(n)]


def _cabinet_walls(material: str, w: float, d: float, h: float, t: float = 0.006) -> str:
    """Top, bottom, sides and back of an open-front box on the table, origin at its base."""
    slabs = [
        ((w / 2, d / 2, t), (0, 0, h - t)),
        ((w / 2, d / 2, t), (0, 0, t)),
        ((t, d / 2, h / 2), (-w / 2 + t, 0, h / 2)),
        ((t, d / 2, h / 2), (w / 2 - t, 0, h / 2)),
        ((w / 2, t, h / 2), (0, d / 2 - t, h / 2)),
    ]
    return "".join(
        f'<geom type="box" size="{_f(size)}" pos="{_f(pos)}" material="{material}"/>'
        for size, pos in slabs
    )


def _bar_handle(p0, p1, material: str, standoff) -> str:
    """A bar handle from ``p0`` to ``p1`` on two standoffs ``standoff`` long (toward +y)."""
    p0, p1, standoff = (np.asarray(v, dtype=np.float64) for v in (p0, p1, standoff))
    return (
        f'<geom type="capsule" size="0.006" fromto="{_f(p0, p1)}" material="{material}"/>'
        + "".join(
            f'<geom type="capsule" size="0.004" fromto="{_f(p, p + standoff)}" '
            f'material="{material}"/>'
            for p in (p0 + (p1 - p0) * 0.1, p1 - (p1 - p0) * 0.1)
        )
    )


def _build_drawer(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    w, d, h = 0.22, 0.20, 0.12
    base = np.array([s * 0.05 + _jitter(rng, 0.03), 0.17 + _jitter(rng, 0.03), 0.0])
    front_y = -d / 2
    handle_z = h * 0.55
    assets = [
        _material("cabinet", _pick(rng, FURNITURE_COLOURS), specular=0.15),
        _material("drawer", NAMED_COLOURS[colour], specular=0.15),
        _material("handle", (0.7, 0.72, 0.75), specular=0.6),
    ]
    drawer_geoms = "".join(
        f'<geom type="box" size="{_f(size)}" pos="{_f(pos)}" material="drawer"/>'
        for size, pos in [
            ((w / 2 - 0.008, 0.008, h / 2 - 0.008), (0, front_y, h / 2)),  # front panel
            ((w / 2 - 0.015, d / 2 - 0.02, 0.004), (0, -0.005, 0.018)),  # bottom
            ((0.004, d / 2 - 0.02, 0.03), (-w / 2 + 0.02, -0.005, 0.045)),
            ((0.004, d / 2 - 0.02, 0.03), (w / 2 - 0.02, -0.005, 0.045)),
        ]
    )
    handle = _bar_handle(
        (-0.04, front_y - 0.03, handle_z),
        (0.04, front_y - 0.03, handle_z),
        "handle",
        (0, 0.022, 0),
    )
    bodies = [
        (
            f'<body name="cabinet" pos="{_f(base)}">{_cabinet_walls("cabinet", w, d, h)}'
            f'<body name="drawer"><joint name="drawer" type="slide" axis="0 -1 0"/>'
            f"{drawer_geoms}{handle}</body></body>"
        )
    ]
    travel = 0.13
    open_ = Action(
        name="open",
        performs="drawer-open",
        part="drawer",
        joint="drawer",
        path=((0.0, 0.0), (1.0, travel)),
        grip="hook",
        contact=(0.0, front_y - 0.03, handle_z),
        approach=(0.0, -0.07, 0.03),
        pitch=0.1,
        roll=0.1,
        heading_gain=0.3,
        duration_s=1.3,
        texts=(
            "opens the drawer",
            "pulls the drawer open",
            "pulls out the drawer",
            f"opens the {colour} drawer",
        ),
    )
    close = Action(
        name="close",
        performs="drawer-close",
        part="drawer",
        joint="drawer",
        path=((0.0, travel), (1.0, 0.0)),
        grip="palm",
        contact=(0.0, front_y - 0.008, h * 0.6),
        approach=(0.0, -0.07, 0.02),
        pitch=1.1,
        roll=0.1,
        heading_gain=0.3,
        duration_s=1.2,
        texts=(
            "closes the drawer",
            "pushes the drawer shut",
            "pushes the drawer closed",
            f"shuts the {colour} drawer",
        ),
    )
    first, second = (close, open_) if start_open else (open_, close)
    return assets, bodies, {"drawer": travel if start_open else 0.0}, _cycle(first, second, n)


def _build_door(rng, s, n, start_open):
    w, d, h = 0.19, 0.16, 0.20
    base = np.array([s * 0.03 + _jitter(rng, 0.03), 0.23 + _jitter(rng, 0.03), 0.0])
    door_colour = _pick(rng, FURNITURE_COLOURS)
    assets = [
        _material("cabinet", _pick(rng, FURNITURE_COLOURS), specular=0.15),
        _material("door", door_colour, specular=0.15),
        _material("handle", (0.7, 0.72, 0.75), specular=0.6),
    ]
    # Hinged on the side away from the acting hand, so that hand pulls the free edge (at +s x).
    hinge = np.array([-s * w / 2, -d / 2 - 0.006, 0.0])
    handle_x = s * (w - 0.03)
    handle = _bar_handle(
        (handle_x, -0.03, h / 2 - 0.045),
        (handle_x, -0.03, h / 2 + 0.045),
        "handle",
        (0, 0.024, 0),
    )
    bodies = [
        (
            f'<body name="door_cabinet" pos="{_f(base)}">{_cabinet_walls("cabinet", w, d, h)}'
            f'<body name="door" pos="{_f(hinge)}">'
            # Positive angles swing the free edge toward the person (-y).
            f'<joint name="door" type="hinge" axis="0 0 {-s}"/>'
            f'<geom type="box" size="{_f(w / 2, 0.006, h / 2 - 0.004)}" '
            f'pos="{_f(s * w / 2, 0, h / 2)}" material="door"/>{handle}</body></body>'
        )
    ]
    angle = 0.9
    common = {
        "part": "door",
        "joint": "door",
        "grip": "grasp",
        "contact": (handle_x, -0.03, h / 2),
        "approach": (0.0, -0.07, 0.02),
        "pitch": 0.1,
        "roll": 0.7,
        "heading_gain": 0.2,
        "duration_s": 1.5,
    }
    open_ = Action(
        name="open",
        performs="door-open",
        path=((0.0, 0.0), (1.0, angle)),
        texts=(
            "opens the cabinet door",
            "opens the door",
            "swings the door open",
            "pulls the cabinet door open",
        ),
        **common,
    )
    close = Action(
        name="close",
        performs="door-close",
        path=((0.0, angle), (1.0, 0.0)),
        texts=("closes the cabinet door", "shuts the door", "pushes the door closed"),
        **common,
    )
    return assets, bodies, {"door": 0.0}, _cycle(open_, close, n)


def _build_button(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    base = np.array([s * 0.07 + _jitter(rng, 0.04), 0.07 + _jitter(rng, 0.04), 0.0])
    assets = [
        _material("button_base", _pick(rng, FURNITURE_COLOURS), specular=0.2),
        _material("button", NAMED_COLOURS[colour], specular=0.4),
    ]
    bodies = [
        (
            f'<body name="button_base" pos="{_f(base)}">'
            '<geom type="box" size="0.045 0.045 0.02" pos="0 0 0.02" material="button_base"/>'
            '<body name="button" pos="0 0 0.048"><joint name="button" type="slide" axis="0 0 -1"/>'
            '<geom type="cylinder" size="0.022 0.008" material="button"/></body></body>'
        )
    ]
    press = Action(
        name="press",
        performs="button-press-topdown",
        part="button",
        joint="button",
        path=((0.0, 0.0), (0.4, 0.01), (0.7, 0.01), (1.0, 0.0)),
        grip="press",
        contact=(0.0, 0.0, 0.017),
        approach=(0.0, -0.02, 0.07),
        pitch=-0.1,
        roll=0.15,
        heading_gain=0.8,
        duration_s=0.9,
        texts=(
            f"presses the {colour} button",
            f"pushes the {colour} button",
            "presses the button",
            f"presses down on the {colour} button",
        ),
    )
    return assets, bodies, {"button": 0.0}, _cycle(press, None, n)


def _build_dial(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    noun = _pick(rng, ("dial", "knob"))
    base = np.array([s * 0.07 + _jitter(rng, 0.04), 0.07 + _jitter(rng, 0.04), 0.0])
    assets = [
        _material("dial_base", _pick(rng, FURNITURE_COLOURS), specular=0.2),
        _material("dial", NAMED_COLOURS[colour], specular=0.3),
        _material("pointer", (0.95, 0.95, 0.95) if colour != "white" else (0.1, 0.1, 0.1)),
    ]
    bodies = [
        (
            f'<body name="dial_base" pos="{_f(base)}">'
            '<geom type="cylinder" size="0.055 0.01" pos="0 0 0.01" material="dial_base"/>'
            '<body name="dial" pos="0 0 0.02"><joint name="dial" type="hinge" axis="0 0 1"/>'
            '<geom type="cylinder" size="0.024 0.016" pos="0 0 0.016" material="dial"/>'
            '<geom type="box" size="0.004 0.017 0.003" pos="0 0.008 0.033" material="pointer"/>'
            "</body></body>"
        )
    ]
    # A right hand turns clockwise seen from above (negative about +z), a left hand the other way.
    angle = -s * 1.2
    direction = "clockwise" if s > 0 else "counterclockwise"
    common = {
        "part": "dial",
        "joint": "dial",
        "grip": "pinch",
        "contact": (0.0, 0.0, 0.026),
        "approach": (0.0, -0.02, 0.07),
        "pitch": 0.0,
        "roll": 0.15,
        "heading_gain": 0.8,
        "duration_s": 1.3,
    }
    turn = Action(
        name="turn",
        performs="dial-turn",
        path=((0.0, 0.0), (1.0, angle)),
        texts=(
            f"turns the {noun}",
            f"turns the {colour} {noun}",
            f"rotates the {colour} {noun}",
            f"turns the {noun} {direction}",
            f"twists the {noun}",
        ),
        **common,
    )
    back = Action(
        name="turn_back",
        performs="dial-turn-back",
        path=((0.0, angle), (1.0, 0.0)),
        texts=(f"turns the {noun} back", f"rotates the {colour} {noun} back"),
        **common,
    )
    return assets, bodies, {"dial": 0.0}, _cycle(turn, back, n)


def _build_peg(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    radius, half = 0.011, 0.055
    hole_z, hole = 0.05, 0.018
    peg = np.array([s * -0.02 + _jitter(rng, 0.03), 0.03 + _jitter(rng, 0.03), radius])
    block_x = peg[0] + s * 0.20  # the block sits on the acting hand's side; its hole faces -s x
    bx, by, bz = 0.035, 0.05, 0.05
    assets = [
        _material("peg", NAMED_COLOURS[colour], specular=0.3),
        _material("block", _pick(rng, FURNITURE_COLOURS), specular=0.15),
    ]
    slabs = [
        ((bx, by, (2 * bz - hole_z - hole) / 2), (0, 0, (2 * bz + hole_z + hole) / 2)),
        ((bx, by, (hole_z - hole) / 2), (0, 0, (hole_z - hole) / 2)),
        ((bx, (by - hole) / 2, hole), (0, -(by + hole) / 2, hole_z)),
        ((bx, (by - hole) / 2, hole), (0, (by + hole) / 2, hole_z)),
    ]
    block = "".join(
        f'<geom type="box" size="{_f(size)}" pos="{_f(pos)}" material="block"/>'
        for size, pos in slabs
    )
    bodies = [
        (
            f'<body name="peg" pos="{_f(peg)}"><freejoint name="peg"/>'
            f'<geom type="capsule" size="{radius}" fromto="{-half} 0 0 {half} 0 0" material="peg"/>'
            "</body>"
        ),
        f'<body name="block" pos="{_f(block_x, peg[1], 0)}">{block}</body>',
    ]
    entrance = block_x - s * bx
    lifted = np.array([peg[0], peg[1], hole_z])
    aligned = np.array([entrance - s * (half + radius + 0.012), peg[1], hole_z])
    inserted = aligned + [s * 0.055, 0.0, 0.0]
    common = {
        "part": "peg",
        "joint": "peg",
        "grip": "pinch",
        "contact": (-s * 0.03, 0.0, 0.004),
        "approach": (0.0, -0.02, 0.07),
        "pitch": 0.05,
        "roll": 0.2,
        "heading_gain": 0.6,
        "duration_s": 1.6,
    }
    insert = Action(
        name="insert",
        performs="peg-insert-side",
        path=((0.0, peg), (0.25, lifted), (0.65, aligned), (1.0, inserted)),
        texts=(
            "inserts the peg into the hole",
            f"puts the {colour} peg into the block",
            f"pushes the {colour} peg into the hole",
            "slides the peg into the block",
        ),
        **common,
    )
    remove = Action(
        name="remove",
        performs="peg-unplug-side",
        path=((0.0, inserted), (0.35, aligned), (0.75, lifted), (1.0, peg)),
        texts=(
            "pulls the peg out of the block",
            f"removes the {colour} peg from the hole",
            "takes the peg out",
        ),
        **common,
    )
    return assets, bodies, {"peg": peg}, _cycle(insert, remove, n)


def _build_window(rng, s, n, start_open):
    width, height = 0.40, 0.22
    base = np.array([s * 0.02 + _jitter(rng, 0.03), 0.22 + _jitter(rng, 0.03), 0.0])
    assets = [
        _material("frame", _pick(rng, FURNITURE_COLOURS), specular=0.2),
        _material("glass", (0.62, 0.76, 0.86), specular=0.8, alpha=0.35),
        _material("handle", (0.7, 0.72, 0.75), specular=0.6),
    ]
    half_w, half_h = width / 2, height / 2
    frame = "".join(
        f'<geom type="box" size="{_f(size)}" pos="{_f(pos)}" material="frame"/>'
        for size, pos in [
            ((0.01, 0.015, half_h), (-half_w, 0, half_h)),
            ((0.01, 0.015, half_h), (half_w, 0, half_h)),
            ((half_w, 0.015, 0.01), (0, 0, 0.01)),
            ((half_w, 0.015, 0.01), (0, 0, height - 0.01)),
            ((0.008, 0.006, half_h - 0.01), (s * 0.004, 0.008, half_h)),  # fixed pane's edge
        ]
    ) + (
        f'<geom type="box" size="{_f(half_w / 2 - 0.01, 0.002, half_h - 0.02)}" '
        f'pos="{_f(s * half_w / 2, 0.008, half_h)}" material="glass"/>'  # the fixed pane
    )
    pane_w = half_w / 2 - 0.005
    pane = "".join(
        f'<geom type="box" size="{_f(size)}" pos="{_f(pos)}" material="frame"/>'
        for size, pos in [
            ((0.008, 0.006, half_h - 0.02), (-pane_w, 0, half_h)),
            ((0.008, 0.006, half_h - 0.02), (pane_w, 0, half_h)),
            ((pane_w, 0.006, 0.008), (0, 0, 0.028)),
            ((pane_w, 0.006, 0.008), (0, 0, height - 0.028)),
        ]
    ) + (
        f'<geom type="box" size="{_f(pane_w - 0.008, 0.002, half_h - 0.03)}" '
        f'pos="0 0 {half_h:.4f}" material="glass"/>'
    )
    # The sliding pane closes the -s half; opening slides it over the fixed pane (toward +s x),
    # pulled by a vertical handle near its -s edge.
    handle_x = -s * (pane_w - 0.03)
    handle = _bar_handle(
        (handle_x, -0.03, half_h - 0.04),
        (handle_x, -0.03, half_h + 0.04),
        "handle",
        (0, 0.024, 0),
    )
    bodies = [
        (
            f'<body name="window" pos="{_f(base)}">{frame}'
            f'<body name="pane" pos="{_f(-s * half_w / 2, -0.012, 0)}">'
            f'<joint name="pane" type="slide" axis="{s} 0 0"/>{pane}{handle}</body></body>'
        )
    ]
    travel = 0.17
    common = {
        "part": "pane",
        "joint": "pane",
        "grip": "grasp",
        "contact": (handle_x, -0.03, half_h),
        "approach": (0.0, -0.07, 0.02),
        "pitch": 0.1,
        "roll": 0.7,
        "heading_gain": 0.2,
        "duration_s": 1.3,
    }
    open_ = Action(
        name="open",
        performs="window-open",
        path=((0.0, 0.0), (1.0, travel)),
        texts=("opens the window", "slides the window open", "pushes the window open"),
        **common,
    )
    close = Action(
        name="close",
        performs="window-close",
        path=((0.0, travel), (1.0, 0.0)),
        texts=("closes the window", "slides the window shut", "slides the window closed"),
        **common,
    )
    first, second = (close, open_) if start_open else (open_, close)
    return assets, bodies, {"pane": travel if start_open else 0.0}, _cycle(first, second, n)


def _build_plate_slide(rng, s, n, start_open):
    (colour,) = _colours(rng, 1)
    noun = _pick(rng, ("plate", "dish"))
    # A low open-front cabinet on the table; the plate slides along the table into it.
    w, d, h = 0.20, 0.14, 0.10
    base = np.array([s * 0.04 + _jitter(rng, 0.03), 0.21 + _jitter(rng, 0.02), 0.0])
    plate = np.array([base[0] + _jitter(rng, 0.02), -0.02 + _jitter(rng, 0.02), 0.006])
    inside = np.array([base[0], base[1] - 0.01, 0.012 + 0.006])  # on the cabinet's bottom slab (top at 2 x 6 mm)
    assets = [
        _material("cabinet", _pick(rng, FURNITURE_COLOURS), specular=0.15),
        _material("plate", NAMED_COLOURS[colour], specular=0.4),
    ]
    bodies = [
        f'<body name="plate_cabinet" pos="{_f(base)}">{_cabinet_walls("cabinet", w, d, h)}</body>',
        (
            f'<body name="plate" pos="{_f(plate)}"><freejoint name="plate"/>'
            '<geom type="cylinder" size="0.045 0.006" material="plate"/></body>'
        ),
    ]
    slide_in = Action(
        name="slide_in",
        performs="plate-slide",
        part="plate",
        joint="plate",
        path=((0.0, plate), (1.0, inside)),
        grip="relaxed",
        contact=(0.0, -0.05, 0.008),
        approach=(0.0, -0.05, 0.04),
        pitch=0.05,
        roll=0.15,
        heading_gain=0.3,
        duration_s=1.4,
        texts=(
            f"slides the {noun} into the cabinet",
            f"pushes the {noun} into the cabinet",
            f"slides the {colour} {noun} into the cabinet",
            f"pushes the {colour} {noun} into the slot",
        ),
    )
    take_out = Action(
        name="take_out",
        performs="plate-slide-back",
        part="plate",
        joint="plate",
        path=((0.0, inside), (1.0, plate)),
        grip="press",
        contact=(0.0, 0.0, 0.008),
        approach=(0.0, -0.06, 0.03),
        pitch=-0.2,
        roll=0.15,
        heading_gain=0.3,
        duration_s=1.4,
        texts=(
            f"takes the {noun} out of the cabinet",
            f"pulls the {noun} out of the cabinet",
            f"drags the {colour} {noun} back out",
        ),
    )
    return assets, bodies, {"plate": plate}, _cycle(slide_in, take_out, n)


# LIBERO's groceries (libero_object, libero_10), by what LIBERO's language calls them, with a shape
# near theirs: ("cylinder", radius, half height) or ("box", half sizes x, y, z).
GROCERIES = (
    ("alphabet soup", ("cylinder", 0.030, 0.036)),
    ("tomato sauce", ("cylinder", 0.030, 0.036)),
    ("cream cheese", ("box", 0.040, 0.028, 0.018)),
    ("butter", ("box", 0.040, 0.025, 0.016)),
    ("chocolate pudding", ("box", 0.034, 0.024, 0.018)),
    ("ketchup", ("cylinder", 0.022, 0.055)),
    ("bbq sauce", ("cylinder", 0.022, 0.055)),
    ("salad dressing", ("cylinder", 0.022, 0.055)),
    ("milk", ("box", 0.028, 0.028, 0.055)),
    ("orange juice", ("box", 0.028, 0.028, 0.055)),
)
BASKET_INNER = (0.09, 0.07)  # half sizes of the basket's floor (x, y)
BASKET_WALL = 0.07  # the walls' height above the table
BASKET_FLOOR = 0.006  # the floor's thickness


def _grocery_geom(shape: tuple, material: str) -> str:
    if shape[0] == "cylinder":
        return f'<geom type="cylinder" size="{_f(shape[1], shape[2])}" material="{material}"/>'
    return f'<geom type="box" size="{_f(shape[1:])}" material="{material}"/>'


def _half_height(shape: tuple) -> float:
    return shape[2] if shape[0] == "cylinder" else shape[3]


def _build_basket(rng, s, n, start_open, *, count: int):
    """``count`` groceries put into a basket one after the other, then taken out in reverse order
    (LIBERO's "pick up the ketchup and place it in the basket"; libero_10's "put both the alphabet
    soup and the tomato sauce in the basket" for two); a third grocery stands by, unmoved."""
    chosen = [GROCERIES[int(i)] for i in rng.choice(len(GROCERIES), size=count + 1, replace=False)]
    colours = _colours(rng, count + 1)
    # The basket stands back on the other side, behind where the idle hand rests; the groceries
    # start on the acting hand's side, clear of the basket and of each other.
    basket = np.array([-s * 0.10 + _jitter(rng, 0.01), 0.20 + _jitter(rng, 0.01), 0.0])
    starts = [np.array([s * 0.12, 0.0, 0.0]), np.array([s * 0.02, 0.07, 0.0])][:count]
    standby = np.array([s * 0.10 + _jitter(rng, 0.02), 0.24 + _jitter(rng, 0.02), 0.0])
    slots = [0.0] if count == 1 else [-0.045, 0.045]  # x offsets of the groceries in the basket
    wx, wy = BASKET_INNER
    t = 0.006
    walls = "".join(
        f'<geom type="box" size="{_f(size)}" pos="{_f(pos)}" material="basket"/>'
        for size, pos in [
            ((wx + t, wy + t, BASKET_FLOOR / 2), (0, 0, BASKET_FLOOR / 2)),
            ((t, wy + t, BASKET_WALL / 2), (-wx - t, 0, BASKET_WALL / 2)),
            ((t, wy + t, BASKET_WALL / 2), (wx + t, 0, BASKET_WALL / 2)),
            ((wx, t, BASKET_WALL / 2), (0, -wy - t, BASKET_WALL / 2)),
            ((wx, t, BASKET_WALL / 2), (0, wy + t, BASKET_WALL / 2)),
        ]
    )
    assets = [_material("basket", _pick(rng, FURNITURE_COLOURS), specular=0.1)]
    assets += [_material(f"grocery{i}", NAMED_COLOURS[c], specular=0.35) for i, c in enumerate(colours)]
    bodies = [f'<body name="basket" pos="{_f(basket)}">{walls}</body>']
    *moved, (_, standby_shape) = chosen
    bodies.append(
        f'<body name="standby" pos="{_f(standby[:2], _half_height(standby_shape))}">'
        f'{_grocery_geom(standby_shape, f"grocery{count}")}</body>'
    )
    initial, puts, takes = {}, [], []
    for i, ((name, shape), start, slot) in enumerate(zip(moved, starts, slots, strict=True)):
        half = _half_height(shape)
        start = start + [_jitter(rng, 0.015), _jitter(rng, 0.015), half]
        inside = basket + [slot, 0.0, BASKET_FLOOR + half]
        carry = BASKET_WALL + half + 0.03  # the grocery's centre while carried over the wall
        up, over = np.array([*start[:2], carry]), np.array([*inside[:2], carry])
        bodies.append(
            f'<body name="item{i}" pos="{_f(start)}"><freejoint name="item{i}"/>{_grocery_geom(shape, f"grocery{i}")}</body>'
        )
        initial[f"item{i}"] = start
        common = {
            "part": f"item{i}",
            "joint": f"item{i}",
            "grip": "grasp",
            # tall ones are held near the top, as a person holds a bottle
            "contact": (0.0, 0.0, max(0.0, half - 0.025)),
            "approach": (0.0, -0.03, 0.07),
            "pitch": 0.15,
            "roll": 0.25,
            "heading_gain": 0.8,
            "duration_s": 1.6,
        }
        puts.append(Action(
            name=f"put_in{i}",
            performs="basket-place",
            path=((0.0, start), (0.3, up), (0.75, over), (1.0, inside)),
            texts=(
                f"puts the {name} in the basket",
                f"places the {name} in the basket",
                f"picks up the {name} and puts it in the basket",
                f"drops the {name} into the basket",
            ),
            **common,
        ))  # fmt: skip
        takes.append(Action(
            name=f"take_out{i}",
            performs="basket-take-out",
            path=((0.0, inside), (0.25, over), (0.7, up), (1.0, start)),
            texts=(
                f"takes the {name} out of the basket",
                f"removes the {name} from the basket",
                f"puts the {name} back on the table",
            ),
            **common,
        ))  # fmt: skip
    order = puts + takes[::-1]  # in one after the other, out in reverse order, again
    return assets, bodies, initial, [order[i % len(order)] for i in range(n)]

# task -> (builder, starts open)
_TASK_BUILDERS = {
    "reach": (_build_reach, False),
    "push": (_build_push, False),
    "pick-place": (_build_pick_place, False),
    "door-open": (_build_door, False),
    "drawer-open": (_build_drawer, False),
    "drawer-close": (_build_drawer, True),
    "button-press-topdown": (_build_button, False),
    "peg-insert-side": (_build_peg, False),
    "window-open": (_build_window, False),
    "window-close": (_build_window, True),
    "dial-turn": (_build_dial, False),
    "plate-slide": (_build_plate_slide, False),
    "basket-place": (functools.partial(_build_basket, count=1), False),
    "basket-place-two": (functools.partial(_build_basket, count=2), False),
}


# ---------------------------------------------------------------------------------------------
# narration

# Narrations the Ego4D reader must drop (clean_narration's "other_person" and "unsure"), one in
# every _DROP_PERIOD narrations of a pass, at positions fixed by task, variant and index.
_DROP_PERIOD = 7
_OTHER_PERSON_TEXTS = (
    "#O man X picks up a cup",
    "#O woman Y looks at C",
    "#O person X walks past the table",
)


def is_dropped_narration(task: str, variant: int, index: int) -> bool:
    """Whether narration ``index`` of a video is written as one the reader must drop."""
    return (index + variant + TASKS.index(task)) % _DROP_PERIOD == 2


def _narration_text(rng, action: Action, acting: str, pronoun: str, dropped: bool, index: int):
    text = _pick(rng, action.texts)
    if dropped:
        if index % 2 == 0:
            return _pick(rng, _OTHER_PERSON_TEXTS)
        return f"#C C {text} #unsure"
    if rng.random() < 0.25:  # "with his right hand": exercises the possessive rewriting
        text = f"{text} with {pronoun} {acting} hand"
    tag = "#C C" if rng.random() < 0.9 else "#c C"
    return f"{tag} {text}"


# ---------------------------------------------------------------------------------------------
# drawing a video


def draw_video_spec(
    task: str,
    variant: int,
    seed: int,
    *,
    num_actions: int = ACTIONS_PER_VIDEO,
    acting: str | None = None,
    idle_hand: str | None = None,
    start_away: bool | None = None,
) -> VideoSpec:
    """The video ``variant`` of ``task`` for ``seed`` (a pure function of its arguments).

    ``acting``, ``idle_hand`` and ``start_away`` override what the seed would choose (tests use
    them for one-hand clips).
    """
    if task not in _TASK_BUILDERS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    if num_actions < 1:
        raise ValueError(f"num_actions must be >= 1, got {num_actions}")
    rng = np.random.default_rng([seed, TASKS.index(task), variant])
    video_uid = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    drawn_acting = _pick(rng, ("left", "right", "right"))  # most people are right-handed
    drawn_idle = _pick(rng, ("resting", "away"))
    drawn_start_away = bool(rng.random() < 0.35)
    acting = acting or drawn_acting
    idle_hand = idle_hand or drawn_idle
    start_away = drawn_start_away if start_away is None else start_away
    if acting not in ("left", "right") or idle_hand not in ("resting", "away"):
        raise ValueError(
            f"acting must be left/right and idle_hand resting/away, got {acting!r}, {idle_hand!r}"
        )
    s = 1 if acting == "right" else -1

    table = _pick(rng, TABLE_LOOKS)
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.6), -1.0])
    appearance = Appearance(
        table_builtin=table[0],
        table_rgb1=table[1],
        table_rgb2=table[2],
        wall_rgb=_pick(rng, WALL_COLOURS),
        light_dir=tuple(light / np.linalg.norm(light)),
        # Total light ~0.9 of full scale: brighter washes skin out, which MediaPipe detects
        # markedly less often (measured on still frames: 60 -> 74 of 252 hands detected).
        light_diffuse=float(rng.uniform(0.35, 0.6)),
        ambient=float(rng.uniform(0.2, 0.35)),
        headlight=float(rng.uniform(0.1, 0.2)),
        skin_rgb=_pick(rng, SKIN_TONES),
        sleeve_rgb=_pick(rng, SLEEVE_COLOURS),
        fovy_deg=float(rng.uniform(56.0, 64.0)),
        head_pos=tuple(HEAD + rng.uniform(-0.025, 0.025, size=3)),
    )
    builder, start_open = _TASK_BUILDERS[task]
    assets, bodies, initial, actions = builder(rng, s, num_actions, start_open)

    speed = float(rng.uniform(0.9, 1.1))
    t = float(rng.uniform(0.5, 0.8)) + (0.3 if start_away else 0.0)
    timeline, narration_times = [], []
    for action in actions:
        t_contact = t + (APPROACH_S + REACH_IN_S) * speed
        t_release = t_contact + action.duration_s * speed
        t_end = t_release + (RELEASE_S + RETREAT_S) * speed
        timeline.append((t, t_contact, t_release, t_end))
        # Ego4D narrations mark one instant inside the action; the clip window is centred on it.
        narration_times.append(0.5 * (t + t_end) + float(rng.uniform(-0.15, 0.15)))
        t = t_end + float(rng.uniform(0.25, 0.5))
    duration = t + float(rng.uniform(0.3, 0.6))

    pronoun = _pick(rng, ("his", "her"))
    narrations = {}
    for pass_index, jitter in ((1, 0.0), (2, 0.3)):
        entries = []
        for i, (action, t_n) in enumerate(zip(actions, narration_times, strict=True)):
            dropped = pass_index == 1 and is_dropped_narration(task, variant, i)
            text = _narration_text(rng, action, acting, pronoun, dropped, i)
            entries.append((float(np.clip(t_n + rng.uniform(-jitter, jitter), 0, duration)), text))
        narrations[f"narration_pass_{pass_index}"] = entries

    return VideoSpec(
        video_uid=video_uid,
        task=task,
        variant=variant,
        acting=acting,
        idle_hand=idle_hand,
        start_away=start_away,
        appearance=appearance,
        scene_assets="\n".join(assets),
        scene_bodies="\n".join(bodies),
        initial=initial,
        actions=tuple(actions),
        timeline=tuple(timeline),
        narration_times=tuple(narration_times),
        narrations=narrations,
        duration_s=duration,
        motion_seed=int(rng.integers(2**31)),
    )


def scene_xml(spec: VideoSpec, width: int, height: int) -> str:
    """The MJCF of a video's scene: table, wall, light, head camera, objects and both hands."""
    a = spec.appearance
    hand_assets, hand_bodies = zip(
        *(
            hand_xml(side, f"{side[0].upper()}_", a.skin_rgb, a.sleeve_rgb)
            for side in ("left", "right")
        ),
        strict=True,
    )
    return f"""<mujoco model="egocentric-{spec.task}">
  <compiler angle="radian"/>
  <option><flag contact="disable" gravity="disable"/></option>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <!-- Speed on a CPU renderer (llvmpipe): no shadows, no multisampling (4x costs ~6x), and
         16 x 8 facets per capsule (the default 28 x 16 doubles the time; edges of a finger a
         few pixels wide look the same) -->
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <headlight ambient="{_f([a.ambient] * 3)}" diffuse="{_f([a.headlight] * 3)}" specular="0.05 0.05 0.05"/>
    <map znear="0.02"/>
  </visual>
  <asset>
    <texture name="table" type="2d" builtin="{a.table_builtin}" rgb1="{_f(a.table_rgb1)}" rgb2="{_f(a.table_rgb2)}" width="256" height="256"/>
    <material name="table" texture="table" texrepeat="10 8" specular="0.1" shininess="0.1"/>
    <material name="wall" rgba="{_f(a.wall_rgb)} 1" specular="0"/>
    {spec.scene_assets}
    {"".join(hand_assets)}
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 2" dir="{_f(a.light_dir)}" diffuse="{_f([a.light_diffuse] * 3)}" castshadow="false"/>
    <geom name="table" type="box" size="0.6 0.4 0.02" pos="0 0.15 -0.02" material="table"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.3 0.3 0.32 1"/>
    <geom name="wall" type="box" size="3 0.02 2" pos="0 0.95 0" material="wall"/>
    <body name="head" mocap="true" pos="{_f(a.head_pos)}">
      <camera name="ego" fovy="{a.fovy_deg:.3f}"/>
    </body>
    {spec.scene_bodies}
    {"".join(hand_bodies)}
  </worldbody>
</mujoco>
"""
