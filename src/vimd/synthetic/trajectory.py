"""Smooth hand-held 6-DoF camera trajectories through a scene's free space.

A trajectory is built from random waypoints: positions follow a smooth random walk at the
configured speed inside the room (kept ``clearance`` metres from every surface), and at each
waypoint the camera looks at a target point that itself random-walks across the room, with a
random roll. Positions are interpolated with a cubic spline (``scipy.interpolate.CubicSpline``)
and orientations with ``scipy.spatial.transform.RotationSpline``, so the motion is C2 in
position and smooth in rotation, as needed for IMU simulation. Poses are camera-to-world
``T_world_cam`` with OpenCV camera axes in a z-up world.

Options beyond the smooth walk (off by default, so the default paths are unchanged; their
draws come from a second random stream):

* ``rotation_segments``: the probability that a waypoint interval is *rotation-dominant*: the
  camera moves only 10 % of its step while the view turns three times as far, as when a user
  pans across a scene (little parallax: the case where the multi-view cost says least).
* ``shake_translation`` / ``shake_rotation_deg``: hand shake, a per-frame random offset in the
  camera frame, low-passed over about two frames (std of the offset in metres / degrees).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from vimd.synthetic.scene import Scene


@dataclass
class TrajectoryOptions:
    """Motion parameters.

    Attributes:
        fps: frame rate in Hz (timestamps ``t0 + i / fps``).
        speed: mean camera speed in m/s (hand-held: 0.3-1 m/s).
        waypoint_interval: seconds between spline waypoints (smaller = more agile).
        target_step: metres the look-at target moves between waypoints (more = more rotation).
        max_roll_deg: random roll about the optical axis at each waypoint.
        height: camera height range in metres.
        clearance: minimum distance in metres from the camera path to any surface.
        min_view_distance: look-at targets are at least this far from the camera.
    """

    fps: float = 10.0
    speed: float = 0.7
    waypoint_interval: float = 1.0
    target_step: float = 0.6
    max_roll_deg: float = 8.0
    height: tuple[float, float] = (0.9, 1.6)
    clearance: float = 0.45
    min_view_distance: float = 2.0
    rotation_segments: float = 0.0
    shake_translation: float = 0.0
    shake_rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fps", "speed", "waypoint_interval", "clearance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrajectoryOptions.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.rotation_segments <= 1.0:
            raise ValueError(
                "TrajectoryOptions.rotation_segments must be in [0, 1], got "
                f"{self.rotation_segments}"
            )
        if self.shake_translation < 0 or self.shake_rotation_deg < 0:
            raise ValueError("TrajectoryOptions: shake amplitudes must be >= 0")


def look_at(position: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation ``(3, 3)`` of an OpenCV camera at ``position`` facing ``target``.

    Columns are the camera x (right), y (down), z (forward) axes in the z-up world.
    """
    f = np.asarray(target, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:  # looking straight up/down: pick any right vector
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f], axis=1)
    return R @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()


def poses_from_splines(
    times: np.ndarray, position: CubicSpline, rotation: RotationSpline
) -> np.ndarray:
    """Sample ``(N, 4, 4)`` poses from position/rotation splines at ``times (N,)``."""
    T = np.tile(np.eye(4), (len(times), 1, 1))
    T[:, :3, :3] = rotation(times).as_matrix()
    T[:, :3, 3] = position(times)
    return T


def _anchor_points(scene: Scene, rng: np.random.Generator, n_random: int = 12) -> np.ndarray:
    """Candidate look-at points ``(M, 3)``: object centres and random points near the walls."""
    room = scene.room
    pts = []
    for prim in scene.primitives[1:]:
        c = getattr(prim, "center", None)
        if c is None:  # cylinders have a ground-plane centre and a height range
            c = np.array([*prim.center_xy, 0.5 * (prim.z0 + prim.z1)])  # type: ignore[attr-defined]
        pts.append(np.asarray(c, dtype=np.float64))
    for _ in range(n_random):
        # A point just in front of a random wall, low enough that the floor is in view.
        q = rng.uniform(room.lo + 0.3, room.hi - 0.3)
        axis, side = int(rng.integers(2)), int(rng.integers(2))
        q[axis] = room.hi[axis] - 0.3 if side else room.lo[axis] + 0.3
        q[2] = rng.uniform(0.1, min(1.2, room.hi[2] - 0.3))
        pts.append(q)
    return np.stack(pts)


def _shake(poses: np.ndarray, opt: TrajectoryOptions, rng: np.random.Generator) -> np.ndarray:
    """Apply hand shake (see the module docstring) to ``(N, 4, 4)`` poses; no-op when off."""
    if opt.shake_translation <= 0 and opt.shake_rotation_deg <= 0:
        return poses
    n = len(poses)
    white = rng.normal(size=(n + 2, 6))
    # Three-tap low-pass, rescaled to unit std: shake is correlated over a couple of frames.
    smooth = (white[:-2] + 2.0 * white[1:-1] + white[2:]) / np.sqrt(6.0)
    out = poses.copy()
    for i in range(n):
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(
            smooth[i, 3:] * np.deg2rad(opt.shake_rotation_deg)
        ).as_matrix()
        E[:3, 3] = smooth[i, :3] * opt.shake_translation
        out[i] = poses[i] @ E
    return out


def random_trajectory(
    scene: Scene,
    n_frames: int,
    seed: int,
    options: TrajectoryOptions | None = None,
    t0: float = 0.0,
    max_attempts: int = 50,
) -> tuple[np.ndarray, np.ndarray]:
    """A collision-free smooth trajectory through ``scene``.

    Args:
        scene: the scene (its room bounds and primitives define free space).
        n_frames: number of camera frames.
        seed: random seed.
        options: motion parameters.
        t0: timestamp of the first frame in seconds.
        max_attempts: waypoint sets tried before giving up.

    Returns:
        ``timestamps (N,)`` in seconds and ``T_world_cam (N, 4, 4)``.

    Raises:
        RuntimeError: if no collision-free path is found (scene too cluttered for the clearance).
    """
    opt = options or TrajectoryOptions()
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    rng = np.random.default_rng(seed)
    room = scene.room
    duration = max((n_frames - 1) / opt.fps, 1e-3)
    # Waypoints every waypoint_interval seconds (independent of the sequence length, so short
    # sequences are not squeezed into fast motion), with half an interval of margin each side
    # so that the spline end conditions do not show in the frames.
    n_way = max(3, int(np.ceil(duration / opt.waypoint_interval)) + 2)
    way_t = t0 - 0.5 * opt.waypoint_interval + opt.waypoint_interval * np.arange(n_way)
    step = opt.speed * (way_t[1] - way_t[0])
    lo = room.lo + opt.clearance
    hi = room.hi - opt.clearance
    if scene.camera_box is None:
        lo[2], hi[2] = max(lo[2], opt.height[0]), min(hi[2], opt.height[1])
    else:  # e.g. in front of a cluttered desk: the scene says where the camera belongs
        lo, hi = np.maximum(lo, scene.camera_box[0]), np.minimum(hi, scene.camera_box[1])
        hi = np.maximum(hi, lo + 1e-3)
    times = t0 + np.arange(n_frames) / opt.fps
    extra = np.random.default_rng([int(seed), 0x5EED])
    for _ in range(max_attempts):
        turning = (
            extra.random(n_way) < opt.rotation_segments
            if opt.rotation_segments > 0
            else np.zeros(n_way, bool)
        )
        pos = [rng.uniform(lo, hi)]
        heading = rng.normal(size=3)
        heading[2] *= 0.2
        for k_way in range(n_way - 1):
            heading = heading / np.linalg.norm(heading) + rng.normal(scale=0.6, size=3) * [
                1,
                1,
                0.3,
            ]
            heading /= np.linalg.norm(heading)
            nxt = pos[-1] + heading * step * rng.uniform(0.7, 1.3) * (
                0.1 if turning[k_way] else 1.0
            )
            # Reflect off the allowed box instead of leaving it.
            over, under = nxt > hi, nxt < lo
            heading = np.where(over | under, -heading, heading)
            nxt = np.clip(nxt, lo, hi)
            pos.append(nxt)
        way_p = np.array(pos)
        # Look-at targets: object centres (depth variety) and points across the room, chosen
        # near a random walk of the previous target so the view turns smoothly.
        anchors = _anchor_points(scene, rng) if scene.anchors is None else scene.anchors
        target = anchors[rng.integers(len(anchors))]
        targets, rolls = [], []
        for k, p in enumerate(way_p):
            turn = 3.0 if k > 0 and turning[k - 1] else 1.0
            wanted = target + rng.normal(scale=opt.target_step * turn, size=3)
            far = np.linalg.norm(anchors[:, :2] - p[None, :2], axis=1) >= opt.min_view_distance
            if np.any(far):
                cands = anchors[far]
                target = cands[np.argmin(np.linalg.norm(cands - wanted[None], axis=1))]
            else:  # look across the room through its centre
                away = -p[:2] / (np.linalg.norm(p[:2]) + 1e-9)
                target = np.array([*(p[:2] + away * opt.min_view_distance), 1.0])
            targets.append(target + rng.normal(scale=0.15, size=3))
            rolls.append(np.deg2rad(rng.uniform(-opt.max_roll_deg, opt.max_roll_deg)))
        rots = Rotation.from_matrix(
            np.stack([look_at(p, q, r) for p, q, r in zip(way_p, targets, rolls, strict=True)])
        )
        pos_spline = CubicSpline(way_t, way_p)
        rot_spline = RotationSpline(way_t, rots)
        dense_t = np.linspace(times[0], times[-1], max(20, 4 * n_frames))
        if scene.free_space_distance(pos_spline(dense_t)).min() >= 0.6 * opt.clearance:
            poses = poses_from_splines(times, pos_spline, rot_spline)
            return times, _shake(poses, opt, extra)
    raise RuntimeError(
        f"random_trajectory: no path with clearance {opt.clearance} m found in {max_attempts} "
        f"attempts (seed {seed}); reduce TrajectoryOptions.clearance or the scene clutter"
    )
