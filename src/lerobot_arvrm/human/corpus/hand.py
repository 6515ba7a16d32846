"""A procedural human hand for MuJoCo: capsule phalanges, ellipsoid palm, arm, 21 keypoint sites.

MediaPipe's hand landmarker detects this hand (a robot hand such as the Shadow Hand it does not, see
``OFFLINE-ASSETS.md``; rates on the corpus: ``benchmarks/results/hand_keypoints.md``), so rendered
videos of it can be scored against exact ground truth.

Hand frame (a right hand; the left hand is its mirror image in ``x``)::

    origin  the wrist keypoint (joint 0)
    +y      toward the fingers (wrist -> middle-finger MCP)
    +z      out of the back of the hand (dorsal side)
    +x      toward the little finger (right hand), toward the thumb (left hand)

Proportions are an adult hand's: 19 cm wrist to middle fingertip, 8.5 cm palm width, phalanx
lengths and radii from anthropometric tables (rounded); metacarpal capsules give the back of
the hand its knuckles, an ellipsoid fills the thumb's web, the fingertips have nails. Each finger
has 4 hinges (MCP flexion and spread, PIP, DIP) and the thumb 4 (CMC flexion and palmar
abduction, MCP, IP): 20 joints, whose angles :data:`POSES` gives for a few grips. Keypoint sites ``<prefix>kp00`` ... ``<prefix>kp20``
sit at the joint centres in MediaPipe order (:data:`~lerobot_arvrm.human.keypoints.JOINT_NAMES`),
the fingertip sites just inside the tip of the distal capsule.

The hand is placed by a free joint at the wrist: ``qpos = [x, y, z, qw, qx, qy, qz, 20 angles]``.
The arm (bare forearm skin near the wrist, then a sleeve) is two more free bodies, forearm and
upper arm, that :func:`arm_poses` places between the wrist and a fixed shoulder, so that a
bending wrist does not swing the arm. Nothing is simulated: the corpus sets ``qpos`` and runs
forward kinematics only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..keypoints import NUM_JOINTS

__all__ = [
    "FINGER_JOINTS",
    "FOREARM_LENGTH",
    "NUM_HAND_JOINTS",
    "POSES",
    "SKIN_TONES",
    "UPPER_ARM_LENGTH",
    "arm_joint_names",
    "arm_poses",
    "hand_xml",
    "keypoint_site_names",
    "matrix_to_quat",
    "root_joint_name",
]

#: Joint names of each finger chain, in the order of the 20-vector of angles (= qpos order).
FINGER_JOINTS = {
    "thumb": ("cmc_flex", "cmc_abd", "mcp", "ip"),
    "index": ("mcp_flex", "mcp_spread", "pip", "dip"),
    "middle": ("mcp_flex", "mcp_spread", "pip", "dip"),
    "ring": ("mcp_flex", "mcp_spread", "pip", "dip"),
    "pinky": ("mcp_flex", "mcp_spread", "pip", "dip"),
}
NUM_HAND_JOINTS = 20
#: Wrist to elbow and elbow to shoulder (metres).
FOREARM_LENGTH = 0.27
UPPER_ARM_LENGTH = 0.30

#: Skin base colours (linear-ish RGB in [0, 1]), light to dark.
SKIN_TONES = (
    (0.93, 0.76, 0.64),
    (0.86, 0.65, 0.52),
    (0.76, 0.55, 0.41),
    (0.64, 0.45, 0.32),
    (0.50, 0.34, 0.24),
    (0.38, 0.25, 0.18),
)


@dataclass(frozen=True)
class _Finger:
    """One finger chain in the right hand's frame: its base point, direction and bones."""

    base: tuple[float, float, float]  # MCP (CMC for the thumb), metres
    direction: tuple[float, float, float]  # bone direction with all joints at 0
    lengths: tuple[float, float, float]  # the three bones, base to tip
    radii: tuple[float, float, float]
    flex_motion: tuple[float, float, float]  # where flexion moves the bone (toward the palm)


_FINGERS = {
    # The thumb starts at the CMC near the wrist and points forward, out and down; its flexion
    # sweeps it across the palm (toward +x and -z).
    "thumb": _Finger(
        (-0.021, 0.024, -0.010),
        (-0.62, 0.72, -0.30),
        (0.043, 0.032, 0.027),
        (0.0125, 0.0105, 0.0095),
        (0.50, 0.10, -0.85),
    ),
    "index": _Finger(
        (-0.029, 0.088, 0.0),
        (-0.08, 1.0, 0.0),
        (0.040, 0.024, 0.020),
        (0.0095, 0.0088, 0.0080),
        (0.0, 0.0, -1.0),
    ),
    "middle": _Finger(
        (-0.009, 0.093, 0.0),
        (0.0, 1.0, 0.0),
        (0.045, 0.028, 0.021),
        (0.0098, 0.0090, 0.0082),
        (0.0, 0.0, -1.0),
    ),
    "ring": _Finger(
        (0.011, 0.088, -0.001),
        (0.06, 1.0, 0.0),
        (0.042, 0.027, 0.020),
        (0.0092, 0.0085, 0.0078),
        (0.0, 0.0, -1.0),
    ),
    "pinky": _Finger(
        (0.029, 0.077, -0.003),
        (0.15, 1.0, 0.0),
        (0.033, 0.020, 0.018),
        (0.0082, 0.0076, 0.0070),
        (0.0, 0.0, -1.0),
    ),
}
# Finger chains in MediaPipe order: thumb 1-4, index 5-8, middle 9-12, ring 13-16, pinky 17-20.
_FINGER_ORDER = ("thumb", "index", "middle", "ring", "pinky")

# The four finger metacarpals run from these points near the wrist to the MCP joints.
_METACARPAL_STARTS = {
    "index": (-0.014, 0.012, -0.002),
    "middle": (-0.004, 0.012, -0.001),
    "ring": (0.006, 0.012, -0.002),
    "pinky": (0.015, 0.012, -0.004),
}
_METACARPAL_RADIUS = 0.0105

# Keypoint sites are markers for forward kinematics only: group 5 is not rendered by default.
_SITE = 'size="0.003" group="5"'
# The fingertip site sits this fraction of the tip radius inside the capsule's end.
_TIP_INSET = 0.35


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# The thenar web's ellipsoid: centre and in-plane axes (from the thumb's base toward the index).
_WEB_CENTRE = (-0.030, 0.050, -0.008)
_WEB_Y = tuple(_unit((-0.35, 1.0, -0.15)))
_WEB_X = tuple(_unit(np.cross(_WEB_Y, (0.0, 0.0, 1.0))))


def _fmt(v) -> str:
    return " ".join(f"{x:.5f}" for x in v)


def _axis_moving(direction: np.ndarray, motion) -> np.ndarray:
    """The hinge axis whose positive rotation turns ``direction`` toward ``motion``."""
    motion = np.asarray(motion, dtype=np.float64)
    motion = motion - np.dot(motion, direction) * direction
    return _unit(np.cross(direction, motion))


def root_joint_name(prefix: str) -> str:
    """The hand's free joint (at the wrist)."""
    return f"{prefix}root"


def arm_joint_names(prefix: str) -> tuple[str, str]:
    """The free joints of the forearm and the upper arm (placed by :func:`arm_poses`)."""
    return f"{prefix}forearm", f"{prefix}upperarm"


def _frame_along(y_axis: np.ndarray, x_hint=(0.0, 0.0, 1.0)) -> np.ndarray:
    """A rotation whose +y is ``y_axis`` and whose +x is as close to ``x_hint`` as it can be."""
    y = _unit(y_axis)
    x = np.asarray(x_hint, dtype=np.float64) - np.dot(x_hint, y) * y
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(y, (0.0, 0.0, 1.0)) if abs(y[2]) < 0.99 else np.cross(y, (0.0, 1.0, 0.0))
    x = _unit(x)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def arm_poses(
    wrist: np.ndarray, hand_rotation: np.ndarray, shoulder: np.ndarray, elbow_hint: np.ndarray
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Poses (position, ``(w, x, y, z)`` quaternion) of the forearm and upper-arm bodies.

    Two-link inverse kinematics: the elbow lies on the circle where an upper arm from
    ``shoulder`` meets a forearm from ``wrist``, on the side ``elbow_hint`` (a direction, e.g.
    down and outward) points to. Beyond reach, the arm is straight toward the wrist.
    Each body's origin is at its distal end (wrist, elbow) and its +y points distally; the
    forearm is rolled with the hand (``hand_rotation``, columns = hand axes), as a forearm
    pronates with it.
    """
    wrist, shoulder = (np.asarray(p, dtype=np.float64) for p in (wrist, shoulder))
    span = wrist - shoulder
    d = float(np.linalg.norm(span))
    axis = span / d
    a, b = UPPER_ARM_LENGTH, FOREARM_LENGTH
    along = float(np.clip((a * a - b * b + d * d) / (2 * d), -a, a))
    hint = np.asarray(elbow_hint, dtype=np.float64)
    hint = hint - np.dot(hint, axis) * axis
    elbow = shoulder + along * axis + math.sqrt(max(a * a - along * along, 0.0)) * _unit(hint)
    forearm = (wrist, matrix_to_quat(_frame_along(wrist - elbow, hand_rotation[:, 0])))
    upper = (elbow, matrix_to_quat(_frame_along(elbow - shoulder)))
    return forearm, upper


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """A rotation matrix (columns = the frame's axes in world) -> MuJoCo's ``(w, x, y, z)``."""
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).ravel())
    return quat


def keypoint_site_names(prefix: str) -> list[str]:
    """The 21 keypoint sites of a hand, MediaPipe order."""
    return [f"{prefix}kp{j:02d}" for j in range(NUM_JOINTS)]


def _angles(thumb, index, middle, ring, pinky) -> np.ndarray:
    return np.array([*thumb, *index, *middle, *ring, *pinky], dtype=np.float64)


#: Joint angles (radians, 20-vectors in :data:`FINGER_JOINTS` order) of the grips the scripted
#: actions use. Spread is positive toward the thumb.
POSES = {
    # fingers straight, a little spread: the pre-grasp hand
    "open": _angles(
        (-0.38, 0.29, -0.17, 0.19),
        (0.10, 0.12, 0.10, 0.05),
        (0.10, 0.0, 0.10, 0.05),
        (0.12, -0.08, 0.12, 0.06),
        (0.15, -0.18, 0.15, 0.08),
    ),
    # a hand at rest: slightly curled, more so toward the little finger
    "relaxed": _angles(
        (-0.37, -0.03, 0.55, 0.71),
        (0.25, 0.05, 0.35, 0.20),
        (0.30, 0.0, 0.40, 0.22),
        (0.35, -0.04, 0.45, 0.25),
        (0.40, -0.08, 0.50, 0.28),
    ),
    # wrapped around a 5 cm object: fingers on its far side, thumb on its near side
    "grasp": _angles(
        (-0.07, 0.03, 1.35, 1.13),
        (0.70, 0.05, 0.90, 0.45),
        (0.75, 0.0, 0.95, 0.45),
        (0.80, -0.04, 1.00, 0.50),
        (0.85, -0.08, 1.05, 0.55),
    ),
    # thumb and index tips together, the other fingers tucked: small knobs, pegs
    "pinch": _angles(
        (0.96, -0.56, 0.12, 0.06),
        (0.60, 0.0, 0.75, 0.35),
        (0.95, 0.0, 1.25, 0.70),
        (1.05, -0.04, 1.30, 0.75),
        (1.10, -0.08, 1.30, 0.75),
    ),
    # index finger out and bent down, the others curled: pressing buttons, touching things
    "press": _angles(
        (0.72, -0.63, 0.64, 0.50),
        (0.55, 0.0, 0.70, 0.30),
        (1.25, 0.0, 1.40, 0.80),
        (1.30, -0.04, 1.40, 0.80),
        (1.30, -0.08, 1.35, 0.80),
    ),
    # an open hand with the fingers together: pushing with the palm
    "palm": _angles(
        (-0.37, -0.22, 0.38, 0.58),
        (0.05, -0.02, 0.05, 0.02),
        (0.05, 0.0, 0.05, 0.02),
        (0.05, 0.02, 0.05, 0.02),
        (0.05, 0.04, 0.05, 0.02),
    ),
    # fingers hooked around a bar handle, the thumb alongside
    "hook": _angles(
        (-0.10, -0.38, 0.86, 0.86),
        (0.55, 0.0, 1.20, 0.75),
        (0.55, 0.0, 1.25, 0.80),
        (0.60, -0.04, 1.25, 0.80),
        (0.65, -0.08, 1.25, 0.80),
    ),
}


def hand_xml(
    side: str,
    prefix: str,
    skin_rgb,
    sleeve_rgb,
    pos=(0.0, 0.0, 0.0),
) -> tuple[str, str]:
    """MJCF of one hand and arm: bodies of the hand (free joint at the wrist), forearm, upper arm.

    Args:
        side: ``"left"`` or ``"right"``; the left hand is the right hand mirrored in ``x``.
        prefix: prefix of every name in the hand (``"L_"``, ``"R_"``), so two hands can coexist.
        skin_rgb, sleeve_rgb: colours in ``[0, 1]``.
        pos: initial wrist position (the corpus overwrites ``qpos`` every frame anyway).
    Returns:
        ``(assets, bodies)``: two ``<material>`` elements for the ``<asset>`` section and three
        ``<body>`` elements for the ``<worldbody>``.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    # A mirror image maps points p -> M p and rotation axes a -> -M a (axes are pseudovectors),
    # so the same joint angles give the mirrored pose.
    mirror = np.diag([-1.0, 1.0, 1.0]) if side == "left" else np.eye(3)

    def point(p) -> str:
        return _fmt(mirror @ np.asarray(p, dtype=np.float64))

    def axis(a) -> str:
        a = _unit(a)
        return _fmt(-(mirror @ a) if side == "left" else a)

    skin = f'material="{prefix}skin"'
    sleeve = f'material="{prefix}sleeve"'
    nail = f'material="{prefix}nail"'
    nail_rgb = 0.55 * np.asarray(skin_rgb) + 0.45 * np.array([1.0, 0.88, 0.86])
    assets = (
        # Skin is matte with a faint sheen, nails shinier and paler; cloth is matte.
        f'<material name="{prefix}skin" rgba="{_fmt(skin_rgb)} 1" specular="0.15" '
        'shininess="0.2"/>\n'
        f'<material name="{prefix}nail" rgba="{_fmt(nail_rgb)} 1" specular="0.5" '
        'shininess="0.6"/>\n'
        f'<material name="{prefix}sleeve" rgba="{_fmt(sleeve_rgb)} 1" specular="0.02"/>'
    )
    lines = [
        # The arm's two bodies, placed each frame by arm_poses: origins at the wrist and the
        # elbow, +y pointing toward the hand.
        f'<body name="{prefix}forearm" pos="{_fmt(pos)}">',
        f'  <freejoint name="{arm_joint_names(prefix)[0]}"/>',
        # The wrist is flatter than it is wide: an ellipsoid in the hand's plane (arm_poses
        # rolls the forearm with the hand), then the sleeve.
        f'  <geom type="ellipsoid" size="0.025 0.07 0.017" pos="0 -0.055 -0.003" {skin}/>',
        (
            f'  <geom type="capsule" size="0.031" fromto="0 -0.10 -0.003 0 -{FOREARM_LENGTH} -0.003" '
            f"{sleeve}/>"
        ),
        "</body>",
        f'<body name="{prefix}upperarm" pos="{_fmt(pos)}">',
        f'  <freejoint name="{arm_joint_names(prefix)[1]}"/>',
        f'  <geom type="capsule" size="0.036" fromto="0 0 0 0 -{UPPER_ARM_LENGTH} 0" {sleeve}/>',
        "</body>",
        f'<body name="{prefix}hand" pos="{_fmt(pos)}">',
        f'  <freejoint name="{root_joint_name(prefix)}"/>',
        # Palm: a flat ellipsoid for its flesh and one capsule per metacarpal, which gives the
        # back of the hand its knuckles and its squarish outline.
        (
            f'  <geom type="ellipsoid" size="0.040 0.047 0.012" pos="{point((0.0, 0.045, -0.004))}" '
            f"{skin}/>"
        ),
        *(
            f'  <geom type="capsule" size="{_METACARPAL_RADIUS}" fromto="{point(start)} '
            f'{point(_FINGERS[name].base)}" {skin}/>'
            for name, start in _METACARPAL_STARTS.items()
        ),
        # The thenar web: the flesh between the thumb's metacarpal and the index finger, which
        # closes the hand's outline there.
        (
            f'  <geom type="ellipsoid" size="0.012 0.032 0.010" pos="{point(_WEB_CENTRE)}" '
            f'xyaxes="{point(_WEB_X)} {point(_WEB_Y)}" {skin}/>'
        ),
        f'  <site name="{prefix}kp00" pos="0 0 0" {_SITE}/>',
    ]
    kp = 1
    for name in _FINGER_ORDER:
        finger = _FINGERS[name]
        d = _unit(finger.direction)
        flex_axis = _axis_moving(d, finger.flex_motion)
        # The second base joint moves the bone sideways: spread for the fingers (toward the
        # thumb), palmar abduction for the thumb (out of the palm's plane, toward the palm side).
        side_axis = _axis_moving(d, (-1.0, 0.0, 0.0) if name != "thumb" else (0.0, 0.0, -1.0))
        joint_names = FINGER_JOINTS[name]
        for bone in range(3):
            start = finger.base if bone == 0 else finger.lengths[bone - 1] * d
            lines.append(
                "  " * (bone + 1) + f'  <body name="{prefix}{name}{bone + 1}" pos="{point(start)}">'
            )
            indent = "  " * (bone + 2)
            axes = [flex_axis, side_axis] if bone == 0 else [flex_axis]
            names = joint_names[:2] if bone == 0 else joint_names[bone + 1 : bone + 2]
            for joint, a in zip(names, axes, strict=True):
                lines.append(
                    f'{indent}<joint name="{prefix}{name}_{joint}" type="hinge" '
                    f'axis="{axis(a)}" limited="false"/>'
                )
            length, radius = finger.lengths[bone], finger.radii[bone]
            # The tip bone's capsule ends (rounded) at the fingertip; inner bones reach the next
            # joint, whose capsule overlaps them there.
            end = length - radius if bone == 2 else length
            lines.append(
                f'{indent}<geom type="capsule" size="{radius:.5f}" '
                f'fromto="0 0 0 {point(end * d)}" {skin}/>'
            )
            lines.append(f'{indent}<site name="{prefix}kp{kp:02d}" pos="0 0 0" {_SITE}/>')
            kp += 1
        tip = (finger.lengths[2] - _TIP_INSET * finger.radii[2]) * d
        lines.append("  " * 4 + f'<site name="{prefix}kp{kp:02d}" pos="{point(tip)}" {_SITE}/>')
        # The nail: a thin ellipsoid on the back of the tip bone (the side flexion moves away
        # from), aligned with the bone.
        back = -_unit(finger.flex_motion - np.dot(finger.flex_motion, d) * d)
        r, length = finger.radii[2], finger.lengths[2]
        centre = (length - 1.6 * r) * d + 0.82 * r * back
        lines.append(
            "  " * 4 + f'<geom type="ellipsoid" size="{0.68 * r:.5f} {0.62 * r:.5f} 0.0016" '
            f'pos="{point(centre)}" xyaxes="{point(np.cross(d, back))} {point(d)}" {nail}/>'
        )
        kp += 1
        lines.extend("  " * (3 - i) + "  </body>" for i in range(3))
    lines.append("</body>")
    if kp != NUM_JOINTS:
        raise AssertionError(f"built {kp} keypoint sites, expected {NUM_JOINTS}")
    return assets, "\n".join(lines)
