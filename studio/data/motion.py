"""Satellite-like motion for ``studio synth``: constant-rate trajectories of an observer relative to
an object (tumble, orbit, flyby), as cameras in the object's own coordinates, and the sun."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

Trajectory = Literal["tumble", "orbit", "flyby"]


def axis_angle(axis, angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _look_at(eye: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[N, 3, 3] R_camera_inertial for cameras at ``eye`` [N, 3] looking at the origin, ``up``
    [3] pointing to the top of the image (OpenCV axes: x right, y down, z forward)."""
    z = -eye / np.linalg.norm(eye, axis=-1, keepdims=True)
    x = np.cross(z, np.broadcast_to(up, z.shape))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def _random_frame(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (columns e1, e2, e3), via QR of a Gaussian matrix."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] = -q[:, 2]
    return q


@dataclasses.dataclass
class Motion:
    """Camera poses of a sequence and what produced them.

    The inertial frame is centred on the object's centre ``c``; the object's attitude
    ``R_inertial_object`` maps object (mesh) directions to inertial ones, so a mesh point X is
    at ``R_inertial_object (X - c)``. The cameras are in mesh coordinates.

    Attributes:
        R: [N, 3, 3] R_camera_world (world = mesh coordinates).
        t: [N, 3].
        times: [N] seconds (one frame per second).
        R_inertial_object: [N, 3, 3] object attitude.
        observer: [N, 3] observer position in the inertial frame.
        sun_inertial: [3] unit vector towards the sun, inertial frame.
        light_dirs: [N, 3] unit vectors towards the sun in mesh coordinates (per ``light_frame``).
        params: the trajectory parameters, JSON-ready.
    """

    R: np.ndarray
    t: np.ndarray
    times: np.ndarray
    R_inertial_object: np.ndarray
    observer: np.ndarray
    sun_inertial: np.ndarray
    light_dirs: np.ndarray
    params: dict


def trajectory(
    kind: Trajectory,
    n: int,
    center: np.ndarray,
    distance: float,
    seed: int = 0,
    sun_phase_deg: float = 45.0,
    light_frame: str = "inertial",
    tumble_turns: float = 1.0,
    observer_arc_deg: float = 20.0,
    flyby_half_angle_deg: float = 50.0,
) -> Motion:
    """Poses of an observer relative to an object, all motions at constant rates.

    - ``tumble``: the object spins about a fixed inertial axis at a constant rate (``tumble_turns``
      over the sequence) from a random attitude; the observer moves slowly on a great circle
      (``observer_arc_deg`` in all). The spin axis makes a random 45-90 deg angle with the mean
      line of sight, so the spin shows many sides.
    - ``orbit``: the object is still; the observer circles it once on a random great circle.
    - ``flyby``: the object is still; the observer moves on a straight line at constant
      velocity, ``distance`` away at closest approach (the middle frame), the line of sight
      sweeping +-``flyby_half_angle_deg``.

    The observer always looks at the object's centre, with image-up along the normal of its
    plane of motion (no roll). The camera in mesh coordinates is the observer's inertial camera
    composed with the object's attitude: ``R = R_camera_inertial R_inertial_object`` and
    ``t = t_inertial - R c``.
    """
    rng = np.random.default_rng(seed)
    E = _random_frame(rng)
    e1, e2, e3 = E[:, 0], E[:, 1], E[:, 2]
    i = np.arange(n, dtype=np.float64)
    times = i.copy()
    R_obj = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    params: dict = {"kind": kind, "seed": seed, "frames": n, "frame_interval_s": 1.0, "distance": distance}
    up = e3
    if kind == "tumble":
        arc = math.radians(observer_arc_deg)
        phi = (i / max(n - 1, 1) - 0.5) * arc
        observer = distance * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        beta, gamma = math.radians(rng.uniform(45, 90)), rng.uniform(0, 2 * math.pi)
        axis = math.cos(beta) * e1 + math.sin(beta) * (math.cos(gamma) * e2 + math.sin(gamma) * e3)
        omega = 2 * math.pi * tumble_turns / n  # rad per frame: frame n would repeat frame 0
        R0 = _random_frame(rng)
        R_obj = np.stack([axis_angle(axis, omega * k) @ R0 for k in i])
        mean_dir = e1
        params.update(
            spin_axis_inertial=axis.tolist(), spin_rate_deg_per_s=math.degrees(omega),
            spin_axis_to_line_of_sight_deg=math.degrees(beta), initial_attitude=R0.tolist(),
            observer_rate_deg_per_s=math.degrees(arc / max(n - 1, 1)), observer_plane_normal=e3.tolist(),
        )
    elif kind == "orbit":
        omega = 2 * math.pi / n
        phi = omega * i
        observer = distance * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        mean_dir = e1
        params.update(observer_rate_deg_per_s=math.degrees(omega), observer_plane_normal=e3.tolist())
    elif kind == "flyby":
        half = distance * math.tan(math.radians(flyby_half_angle_deg))
        s = (i / max(n - 1, 1) * 2 - 1) * half
        observer = distance * e1 + s[:, None] * e2
        mean_dir = e1
        params.update(
            closest_approach=(distance * e1).tolist(), velocity=(e2 * (2 * half / max(n - 1, 1))).tolist(),
            closest_approach_time_s=float((n - 1) / 2), observer_plane_normal=e3.tolist(),
        )
    else:
        raise ValueError(f"unknown trajectory {kind!r}; choose tumble, orbit or flyby")

    R_ci = _look_at(observer, up)  # [N, 3, 3] camera <- inertial
    t_ci = -np.einsum("nij,nj->ni", R_ci, observer)
    R = R_ci @ R_obj
    t = t_ci - np.einsum("nij,j->ni", R, center)

    # Sun: sun_phase from the mean observer direction, at a random azimuth about it.
    az = rng.uniform(0, 2 * math.pi)
    ph = math.radians(sun_phase_deg)
    sun = math.cos(ph) * mean_dir + math.sin(ph) * (math.cos(az) * np.cross(e3, mean_dir) + math.sin(az) * e3)
    sun /= np.linalg.norm(sun)
    if light_frame == "inertial":
        light = np.einsum("nji,j->ni", R_obj, sun)  # R_obj^T sun
    elif light_frame == "object":
        light = np.broadcast_to(R_obj[0].T @ sun, (n, 3)).copy()
    elif light_frame == "camera":
        sun_cam = R_ci[0] @ sun  # the first view's phase geometry, kept in every view
        light = np.einsum("nji,j->ni", R, sun_cam)
    else:
        raise ValueError(f"unknown light_frame {light_frame!r}")
    params.update(center=np.asarray(center).tolist())
    return Motion(R, t, times, R_obj, observer, sun, light, params)


def camera_distance(radius: float, fov_deg: float, fill: float) -> float:
    """Distance at which a sphere of ``radius`` spans ``fill`` of the image height."""
    half = math.atan(fill * math.tan(math.radians(fov_deg) / 2))
    return radius / math.sin(half)
