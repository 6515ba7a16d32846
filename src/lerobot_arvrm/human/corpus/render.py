"""Rendering a :class:`~.scenes.VideoSpec`: frames from the head camera and exact keypoints.

:class:`VideoRenderer` poses the scene for a time ``t`` (objects along their paths, the acting
hand through its action phases, the idle hand, the head), renders the head camera and projects
the 42 keypoint sites with the same pinhole camera MuJoCo renders with:

    u = W/2 + f x_c / d,   v = H/2 - f y_c / d,   f = (H/2) / tan(fovy/2),   d = -z_c

where ``(x_c, y_c, z_c)`` is a site in the camera frame (MuJoCo cameras look along -z, y up) and
``d`` its depth. ``(u, v)`` are continuous pixel coordinates (pixel ``(i, j)`` covers
``[j, j+1) x [i, i+1)``), which is also what MediaPipe's normalised landmarks times ``W``, ``H``
mean. A hand is *present* (in view) when at least :data:`MIN_JOINTS_IN_VIEW` of its 21 keypoints
project inside the frame in front of the camera. Frames are softened like a camera's
(:data:`LENS_BLUR`); the blur moves no keypoint.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..keypoints import HANDS, pixels_to_canonical
from .hand import (
    NUM_HAND_JOINTS,
    POSES,
    arm_joint_names,
    arm_poses,
    keypoint_site_names,
    matrix_to_quat,
    root_joint_name,
)
from .scenes import (
    APPROACH_S,
    ELBOW_HINT,
    GRIP_POINTS,
    LOOK_AT,
    OUT_OF_VIEW,
    REACH_IN_S,
    RELEASE_S,
    REST,
    RESTING_ON_TABLE,
    RETREAT_S,
    SHOULDER,
    Action,
    VideoSpec,
    hand_rotation,
    heading_toward,
    scene_xml,
)

__all__ = ["LENS_BLUR", "MIN_JOINTS_IN_VIEW", "FrameTruth", "VideoRenderer"]

#: A hand with at least this many of its 21 keypoints inside the frame is present (in view).
MIN_JOINTS_IN_VIEW = 11
#: Gaussian blur of every frame, sigma as a fraction of the frame's side (1 px at 256): a CPU
#: renderer draws aliased, razor-sharp edges (no multisampling, which costs ~6x), camera images
#: are soft. Measured with benchmarks/bench_hand_keypoints.py on the default corpus rendered
#: without and with it: MediaPipe detects 58% -> 68% of the hands at 3 fps, 69% -> 80% at 30 fps;
#: median joint error (3 fps) 5.4 -> 5.6 px.
LENS_BLUR = 1.0 / 256

_PREFIX = {"left": "L_", "right": "R_"}


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one frame, hands ``(left, right)``.

    Attributes:
        keypoints: float32 ``(2, 21, 3)`` canonical coordinates; zeros for absent hands.
        present: bool ``(2,)``.
        pixels: float32 ``(2, 21, 2)`` pixel positions ``(u, v)``; zeros for absent hands.
    """

    keypoints: np.ndarray
    present: np.ndarray
    pixels: np.ndarray


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _phase(t: float, start: float, end: float) -> float:
    return _smoothstep((t - start) / (end - start)) if end > start else float(t >= end)


def _slerp(r0: np.ndarray, r1: np.ndarray, u: float) -> np.ndarray:
    """Rotation matrices ``r0 -> r1`` at fraction ``u`` (geodesic)."""
    delta = r0.T @ r1
    angle = math.acos(min(max((np.trace(delta) - 1.0) / 2.0, -1.0), 1.0))
    if angle < 1e-6:
        return r1.copy()
    axis = np.array(
        [delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0], delta[1, 0] - delta[0, 1]]
    )
    axis /= 2.0 * math.sin(angle)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = angle * u
    return r0 @ (np.eye(3) + math.sin(a) * k + (1.0 - math.cos(a)) * (k @ k))


@dataclass(frozen=True)
class _Pose:
    pos: np.ndarray
    rot: np.ndarray

    def blend(self, other: _Pose, u: float) -> _Pose:
        return _Pose(self.pos + (other.pos - self.pos) * u, _slerp(self.rot, other.rot, u))


@dataclass(frozen=True)
class _ActionPoses:
    """The acting hand's key poses of one action (world frame) and its grip on the part."""

    pre: _Pose
    contact: _Pose
    release: _Pose
    post: _Pose
    rel_pos: np.ndarray  # wrist in the part's frame while attached
    rel_rot: np.ndarray


class VideoRenderer:
    """Frames and ground truth of one video spec at ``width x height``.

    Args:
        spec: the video (see :func:`~.scenes.draw_video_spec`).
        width, height: frame size in pixels.
    """

    def __init__(self, spec: VideoSpec, width: int, height: int):
        import mujoco

        self._mj = mujoco
        self.spec = spec
        self.width, self.height = int(width), int(height)
        self.model = mujoco.MjModel.from_xml_string(scene_xml(spec, self.width, self.height))
        self.data = mujoco.MjData(self.model)
        self._camera = self.model.camera("ego").id
        self._focal = (self.height / 2) / math.tan(math.radians(spec.appearance.fovy_deg) / 2)
        self._object_qpos = {
            name: int(self.model.jnt_qposadr[self.model.joint(name).id])
            for name in {a.joint for a in spec.actions if a.joint} | set(spec.initial)
        }
        self._hand_qpos = {
            side: int(self.model.jnt_qposadr[self.model.joint(root_joint_name(p)).id])
            for side, p in _PREFIX.items()
        }
        self._arm_qpos = {
            side: [int(self.model.jnt_qposadr[self.model.joint(n).id]) for n in arm_joint_names(p)]
            for side, p in _PREFIX.items()
        }
        self._sites = np.array(
            [[self.model.site(n).id for n in keypoint_site_names(_PREFIX[side])] for side in HANDS]
        )  # (2, 21)
        # Small smooth motions (head, gaze, hands at rest): per axis, two sines of random
        # frequency and phase.
        motion = np.random.default_rng(spec.motion_seed)
        self._wobble = {
            name: (motion.uniform(0.15, 0.6, size=(3, 2)), motion.uniform(0, 2 * np.pi, (3, 2)))
            for name in ("head", "look", "acting", "idle")
        }
        self._grip_points = self._measure_grip_points()
        self._rest, self._start, self._idle = self._fixed_poses()
        self._poses = [self._action_poses(i) for i in range(len(spec.actions))]
        self._renderer = None

    # --- posing -----------------------------------------------------------------------------

    def _measure_grip_points(self) -> dict[tuple[str, str], np.ndarray]:
        """Each grip's grip point in the hand frame, by forward kinematics of the hand alone."""
        data = self._mj.MjData(self.model)
        points = {}
        for side in HANDS:
            adr = self._hand_qpos[side]
            for grip, (joints, offset) in GRIP_POINTS.items():
                data.qpos[adr : adr + 7] = [0, 0, 0, 1, 0, 0, 0]
                data.qpos[adr + 7 : adr + 7 + NUM_HAND_JOINTS] = POSES[grip]
                self._mj.mj_kinematics(self.model, data)
                sites = self._sites[HANDS.index(side)]
                points[side, grip] = data.site_xpos[sites[list(joints)]].mean(axis=0) + offset
        return points

    def _sign(self, side: str) -> int:
        return 1 if side == "right" else -1

    def _natural_pose(self, side: str, anchor: np.ndarray, pitch: float, roll: float) -> _Pose:
        s = self._sign(side)
        pos = anchor * [s, 1, 1]
        return _Pose(pos, hand_rotation(s, heading_toward(s, pos), pitch, roll))

    def _fixed_poses(self) -> tuple[_Pose, _Pose, _Pose]:
        """Acting hand's rest and start poses; the idle hand's pose."""
        spec = self.spec
        other = "left" if spec.acting == "right" else "right"
        rest = self._natural_pose(spec.acting, REST, 0.15, 0.2)
        away = self._natural_pose(spec.acting, OUT_OF_VIEW, 0.0, 0.8)
        if spec.idle_hand == "resting":
            idle = self._natural_pose(other, RESTING_ON_TABLE, 0.05, 0.1)
        else:
            idle = self._natural_pose(other, OUT_OF_VIEW, 0.0, 0.8)
        return rest, away if spec.start_away else rest, idle

    def _set_objects(self, data, t: float) -> None:
        """Object joints at time ``t``: each holds its last action's end value, or moves."""
        for joint, value in self.spec.initial.items():
            self._write_joint(data, joint, value)
        for action, (_, t_contact, t_release, _) in zip(
            self.spec.actions, self.spec.timeline, strict=True
        ):
            if t < t_contact:
                break
            if action.joint is not None:
                u = min((t - t_contact) / (t_release - t_contact), 1.0)
                self._write_joint(data, action.joint, _path_value(action.path, u))

    def _write_joint(self, data, joint: str, value) -> None:
        adr = self._object_qpos[joint]
        value = np.asarray(value, dtype=np.float64)
        if value.ndim:  # a free joint: position, orientation unchanged
            data.qpos[adr : adr + 7] = [*value, 1.0, 0.0, 0.0, 0.0]
        else:
            data.qpos[adr] = value

    def _part_pose(self, data, part: str) -> _Pose:
        body = self.model.body(part).id
        return _Pose(data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy())

    def _action_poses(self, index: int) -> _ActionPoses:
        action: Action = self.spec.actions[index]
        _, t_contact, t_release, _ = self.spec.timeline[index]
        side, s = self.spec.acting, self.spec.side_sign
        data = self._mj.MjData(self.model)
        self._set_objects(data, t_contact)
        self._mj.mj_kinematics(self.model, data)
        part = self._part_pose(data, action.part)
        contact_world = part.pos + part.rot @ np.asarray(action.contact)
        heading = action.heading_gain * heading_toward(s, contact_world)
        rot = hand_rotation(s, heading, action.pitch, action.roll)
        wrist = contact_world - rot @ self._grip_points[side, action.grip]
        rel_pos, rel_rot = part.rot.T @ (wrist - part.pos), part.rot.T @ rot
        approach = np.asarray(action.approach)
        self._set_objects(data, t_release)
        self._mj.mj_kinematics(self.model, data)
        part_end = self._part_pose(data, action.part)
        release = _Pose(part_end.pos + part_end.rot @ rel_pos, part_end.rot @ rel_rot)
        return _ActionPoses(
            pre=_Pose(wrist + part.rot @ approach, rot),
            contact=_Pose(wrist, rot),
            release=release,
            post=_Pose(release.pos + part_end.rot @ approach, release.rot),
            rel_pos=rel_pos,
            rel_rot=rel_rot,
        )

    def _wobble_at(self, name: str, t: float, amplitude: float) -> np.ndarray:
        freq, phase = self._wobble[name]
        return amplitude * np.sin(2 * np.pi * freq * t + phase).sum(axis=1) / 2

    def _acting_hand(self, t: float) -> tuple[_Pose, np.ndarray]:
        """The acting hand's wrist pose and finger angles at ``t`` (objects already posed)."""
        spec = self.spec
        rest = _Pose(self._rest.pos + self._wobble_at("acting", t, 0.004), self._rest.rot)
        previous = self._start if t < spec.timeline[0][0] else rest
        for index, (t0, t_contact, t_release, t_end) in enumerate(spec.timeline):
            if t < t0:
                break
            if t >= t_end:
                previous = rest
                continue
            poses, action = self._poses[index], spec.actions[index]
            start = self._start if index == 0 else rest
            t_pre = t_contact - (t_contact - t0) * REACH_IN_S / (APPROACH_S + REACH_IN_S)
            t_post = t_release + (t_end - t_release) * RELEASE_S / (RELEASE_S + RETREAT_S)
            grip = POSES[action.grip]
            if t < t_pre:
                u = _phase(t, t0, t_pre)
                return start.blend(poses.pre, u), _lerp(POSES["relaxed"], POSES["open"], u)
            if t < t_contact:
                u = _phase(t, t_pre, t_contact)
                return poses.pre.blend(poses.contact, u), _lerp(POSES["open"], grip, u)
            if t < t_release:
                part = self._part_pose(self.data, action.part)
                return _Pose(part.pos + part.rot @ poses.rel_pos, part.rot @ poses.rel_rot), grip
            if t < t_post:
                u = _phase(t, t_release, t_post)
                return poses.release.blend(poses.post, u), _lerp(grip, POSES["open"], u)
            u = _phase(t, t_post, t_end)
            return poses.post.blend(rest, u), _lerp(POSES["open"], POSES["relaxed"], u)
        return previous, POSES["relaxed"]

    def _head(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera position and look-at point: small head motion, glancing at each action."""
        spec = self.spec
        look = LOOK_AT + [spec.side_sign * 0.03, 0.0, 0.0]
        for poses, (t0, *_) in zip(self._poses, spec.timeline, strict=True):
            look = look + (0.35 * (poses.contact.pos - look) * [1, 1, 0]) * _phase(
                t, t0 - 0.4, t0 + 0.4
            )
        pos = np.asarray(spec.appearance.head_pos) + self._wobble_at("head", t, 0.006)
        return pos, look + self._wobble_at("look", t, 0.012)

    def pose(self, t: float) -> None:
        """Pose the scene for time ``t`` (seconds) and run forward kinematics."""
        mj, data = self._mj, self.data
        self._set_objects(data, t)
        head_pos, look = self._head(t)
        forward = (look - head_pos) / np.linalg.norm(look - head_pos)
        right = np.cross(forward, (0.0, 0.0, 1.0))
        right /= np.linalg.norm(right)
        data.mocap_pos[0] = head_pos
        data.mocap_quat[0] = matrix_to_quat(
            np.stack([right, np.cross(right, forward), -forward], 1)
        )
        mj.mj_kinematics(self.model, data)  # part poses for the attached hand

        acting = self._acting_hand(t)
        idle = (
            _Pose(self._idle.pos + self._wobble_at("idle", t, 0.003), self._idle.rot),
            POSES["relaxed"],
        )
        hands = {self.spec.acting: acting, "left" if self.spec.acting == "right" else "right": idle}
        for side, (wrist, fingers) in hands.items():
            adr = self._hand_qpos[side]
            data.qpos[adr : adr + 3] = wrist.pos
            data.qpos[adr + 3 : adr + 7] = matrix_to_quat(wrist.rot)
            data.qpos[adr + 7 : adr + 7 + NUM_HAND_JOINTS] = fingers
            mirror = np.array([self._sign(side), 1.0, 1.0])
            for adr, (pos, quat) in zip(
                self._arm_qpos[side],
                arm_poses(wrist.pos, wrist.rot, SHOULDER * mirror, ELBOW_HINT * mirror),
                strict=True,
            ):
                data.qpos[adr : adr + 3], data.qpos[adr + 3 : adr + 7] = pos, quat
        mj.mj_kinematics(self.model, data)
        mj.mj_camlight(self.model, data)

    # --- outputs ----------------------------------------------------------------------------

    def truth(self) -> FrameTruth:
        """Ground truth of the posed frame."""
        cam_pos = self.data.cam_xpos[self._camera]
        cam_rot = self.data.cam_xmat[self._camera].reshape(3, 3)
        points = self.data.site_xpos[self._sites]  # (2, 21, 3) world
        local = (points - cam_pos) @ cam_rot  # camera frame: R^T (p - c), row-wise
        depth = -local[..., 2]
        safe = np.where(depth > 1e-6, depth, np.inf)
        u = self.width / 2 + self._focal * local[..., 0] / safe
        v = self.height / 2 - self._focal * local[..., 1] / safe
        pixels = np.stack([u, v], axis=-1)
        inside = (depth > 1e-6) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        present = inside.sum(axis=-1) >= MIN_JOINTS_IN_VIEW
        keypoints = pixels_to_canonical(pixels, depth, self.width, self.height)
        keep = present[:, None, None]
        return FrameTruth(
            keypoints=np.where(keep, keypoints, 0.0).astype(np.float32),
            present=present,
            pixels=np.where(keep, pixels, 0.0).astype(np.float32),
        )

    def render(self) -> np.ndarray:
        """uint8 ``(H, W, 3)`` RGB of the posed frame from the head camera, lens-softened."""
        import cv2  # a LeRobot dependency; 5x faster than PIL's blur here

        if self._renderer is None:
            self._renderer = self._mj.Renderer(self.model, self.height, self.width)
        self._renderer.update_scene(self.data, camera=self._camera)
        sigma = LENS_BLUR * max(self.width, self.height)
        return cv2.GaussianBlur(self._renderer.render(), (0, 0), sigmaX=sigma)

    def frames(self, fps: float) -> Iterator[tuple[np.ndarray, FrameTruth]]:
        """``(frame, truth)`` for frames ``i / fps``, ``i < spec.num_frames(fps)``."""
        for i in range(self.spec.num_frames(fps)):
            self.pose(i / fps)
            yield self.render(), self.truth()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _lerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    return a + (b - a) * u


def _path_value(path: tuple, u: float):
    """A keyframed path ``((s, value), ...)`` at ``s = u``, eased within each segment."""
    for (s0, v0), (s1, v1) in itertools.pairwise(path):
        if u <= s1:
            w = _phase(u, s0, s1)
            return np.asarray(v0, dtype=np.float64) + (np.asarray(v1) - np.asarray(v0)) * w
    return np.asarray(path[-1][1], dtype=np.float64)
