"""Satellite-like motion for ``studio synth``: trajectories of an observer relative to an object
(tumble, torque-free, orbit, flyby), as cameras in the object's own coordinates, and the sun.

``torque-free`` is the physical motion of an uncontrolled rigid body: Euler's equations
``I w' = (I w) x w`` in the principal frame with the attitude integrated as a unit quaternion
(:func:`torque_free_rotation`, RK4); the angular momentum is fixed in inertial space and the body
precesses about it. The others move at constant rates."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

Trajectory = Literal["tumble", "torque-free", "orbit", "flyby"]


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


# ------------------------------------------------------------------ torque-free rigid body
def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of [..., 4] quaternions (w, x, y, z)."""
    pw, pv, qw, qv = p[..., :1], p[..., 1:], q[..., :1], q[..., 1:]
    return np.concatenate([pw * qw - (pv * qv).sum(-1, keepdims=True), pw * qv + qw * pv + np.cross(pv, qv)], -1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """[..., 4] unit quaternions (w, x, y, z) -> [..., 3, 3] rotation matrices."""
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations -> [..., 4] unit quaternions (w, x, y, z), w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def torque_free_rhs(state: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """Time derivative of ``state = [q (w, x, y, z), w_body (3)]`` ([..., 7]) of a free rigid body.

    Euler's equations in the principal frame, ``I w' = (I w) x w`` (no torque), and the attitude
    kinematics ``q' = q (0, w) / 2`` (``q`` maps body to inertial directions).
    """
    q, w = state[..., :4], state[..., 4:]
    dw = np.cross(inertia * w, w) / inertia
    dq = 0.5 * _quat_mul(q, np.concatenate([np.zeros_like(w[..., :1]), w], -1))
    return np.concatenate([dq, dw], -1)


def torque_free_rotation(
    inertia: np.ndarray, w_body: np.ndarray, times: np.ndarray, R0: np.ndarray | None = None, substeps: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """Attitude of torque-free rigid bodies at ``times``, integrated by RK4 (quaternion renormalized).

    Batched over leading dimensions ``...`` (one body per entry).

    Args:
        inertia: [..., 3] principal moments (any units: only their ratios matter for the path).
        w_body: [..., 3] angular velocity at ``times[0]`` in the principal (body) frame, rad per
            unit time.
        times: [N] sample times, monotonic (decreasing integrates backwards).
        R0: [..., 3, 3] R_inertial_body at ``times[0]`` (identity when None).
        substeps: RK4 steps between consecutive samples (32 per 6-degree frame: 1e-10 rad drift).

    Returns:
        R_inertial_body [..., N, 3, 3] and the body angular velocity [..., N, 3] at every sample.
    """
    inertia = np.asarray(inertia, dtype=np.float64)
    w_body = np.asarray(w_body, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    batch = np.broadcast_shapes(inertia.shape[:-1], w_body.shape[:-1], () if R0 is None else np.shape(R0)[:-2])
    R0 = np.broadcast_to(np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64), batch + (3, 3))
    inertia = np.broadcast_to(inertia, batch + (3,))
    x = np.concatenate([matrix_to_quat(R0), np.broadcast_to(w_body, batch + (3,))], -1)
    out = [x.copy()]
    for k in range(1, len(times)):
        h = (times[k] - times[k - 1]) / substeps
        for _ in range(substeps):
            k1 = torque_free_rhs(x, inertia)
            k2 = torque_free_rhs(x + 0.5 * h * k1, inertia)
            k3 = torque_free_rhs(x + 0.5 * h * k2, inertia)
            k4 = torque_free_rhs(x + h * k3, inertia)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            x = np.concatenate([x[..., :4] / np.linalg.norm(x[..., :4], axis=-1, keepdims=True), x[..., 4:]], -1)
        out.append(x.copy())
    X = np.stack(out, -2)  # [..., N, 7]
    return quat_to_matrix(X[..., :4]), X[..., 4:]


def mesh_inertia(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """Centre of mass [3] and inertia tensor [3, 3] (about it, mesh axes) of a solid of unit density.

    The mesh itself when it is watertight, else its convex hull (a scene of open sheets and
    overlapping parts has no volume of its own; the hull keeps its extent and mass distribution
    roughly, which is what the tumble's precession depends on). Returns which one was used.
    """
    import trimesh

    m = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=True)
    used = "mesh"
    if not (m.is_watertight and m.is_volume):
        m, used = m.convex_hull, "convex hull"
    return np.asarray(m.center_mass, dtype=np.float64), np.asarray(m.moment_inertia, dtype=np.float64), used


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector ``a`` to unit vector ``b``."""
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return axis_angle(perp, math.pi)
    return axis_angle(v, math.atan2(np.linalg.norm(v), c))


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


def _drifting_observer(i: np.ndarray, distance: float, e1: np.ndarray, e2: np.ndarray, arc: float) -> np.ndarray:
    """[N, 3] observer positions on a great circle (plane e1, e2), ``arc`` radians in all, centred on e1."""
    phi = (i / max(len(i) - 1, 1) - 0.5) * arc
    return distance * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def _inclined_axis(rng: np.random.Generator, E: np.ndarray) -> tuple[np.ndarray, float]:
    """A random unit axis at 45-90 deg from the mean line of sight E[:, 0], and that angle (radians)."""
    e1, e2, e3 = E[:, 0], E[:, 1], E[:, 2]
    beta, gamma = math.radians(rng.uniform(45, 90)), rng.uniform(0, 2 * math.pi)
    return math.cos(beta) * e1 + math.sin(beta) * (math.cos(gamma) * e2 + math.sin(gamma) * e3), beta


def _tumble(
    rng: np.random.Generator, E: np.ndarray, i: np.ndarray, distance: float, tumble_turns: float, observer_arc_deg: float
) -> tuple[np.ndarray, np.ndarray, dict]:
    """``tumble``: observer [N, 3], R_inertial_object [N, 3, 3] (a constant-rate spin), the parameters."""
    n = len(i)
    arc = math.radians(observer_arc_deg)
    observer = _drifting_observer(i, distance, E[:, 0], E[:, 1], arc)
    axis, beta = _inclined_axis(rng, E)
    omega = 2 * math.pi * tumble_turns / n  # rad per frame: frame n would repeat frame 0
    R0 = _random_frame(rng)
    R_obj = np.stack([axis_angle(axis, omega * k) @ R0 for k in i])
    params = {
        "spin_axis_inertial": axis.tolist(), "spin_rate_deg_per_s": math.degrees(omega),
        "spin_axis_to_line_of_sight_deg": math.degrees(beta), "initial_attitude": R0.tolist(),
        "observer_rate_deg_per_s": math.degrees(arc / max(n - 1, 1)), "observer_plane_normal": E[:, 2].tolist(),
    }
    return observer, R_obj, params


def _orbit(E: np.ndarray, i: np.ndarray, distance: float) -> tuple[np.ndarray, dict]:
    """``orbit``: observer [N, 3] once round a great circle (plane e1, e2), the parameters."""
    omega = 2 * math.pi / len(i)
    phi = omega * i
    observer = distance * (np.cos(phi)[:, None] * E[:, 0] + np.sin(phi)[:, None] * E[:, 1])
    return observer, {"observer_rate_deg_per_s": math.degrees(omega), "observer_plane_normal": E[:, 2].tolist()}


def _flyby(E: np.ndarray, i: np.ndarray, distance: float, flyby_half_angle_deg: float) -> tuple[np.ndarray, dict]:
    """``flyby``: observer [N, 3] on the line ``distance`` e1 + s e2 at constant velocity, the parameters."""
    n = len(i)
    e1, e2 = E[:, 0], E[:, 1]
    half = distance * math.tan(math.radians(flyby_half_angle_deg))
    s = (i / max(n - 1, 1) * 2 - 1) * half
    observer = distance * e1 + s[:, None] * e2
    params = {
        "closest_approach": (distance * e1).tolist(), "velocity": (e2 * (2 * half / max(n - 1, 1))).tolist(),
        "closest_approach_time_s": float((n - 1) / 2), "observer_plane_normal": E[:, 2].tolist(),
    }
    return observer, params


def _principal_frame(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments [3] (ascending) and axes P [3, 3] (columns, a right-handed frame) of ``inertia``."""
    moments, P = np.linalg.eigh(np.asarray(inertia, dtype=np.float64))  # ascending; columns: principal axes
    if np.linalg.det(P) < 0:
        P[:, 2] = -P[:, 2]
    return moments, P


def _torque_free(
    rng: np.random.Generator, E: np.ndarray, i: np.ndarray, distance: float, tumble_turns: float,
    observer_arc_deg: float, inertia: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """``torque-free``: observer [N, 3], R_inertial_object [N, 3, 3] (Euler's equations), the parameters."""
    n = len(i)
    arc = math.radians(observer_arc_deg)
    observer = _drifting_observer(i, distance, E[:, 0], E[:, 1], arc)
    L_axis, beta = _inclined_axis(rng, E)
    moments, P = _principal_frame(inertia)
    Ip = moments / moments.mean()
    k = int(rng.choice([0, 2]))  # minor or major axis
    j, l = [a for a in range(3) if a != k]
    nut, psi = math.radians(rng.uniform(15, 30)), rng.uniform(0, 2 * math.pi)
    w_dir = np.zeros(3)
    w_dir[k], w_dir[j], w_dir[l] = math.cos(nut), math.sin(nut) * math.cos(psi), math.sin(nut) * math.sin(psi)
    w_body = w_dir * 2 * math.pi * tumble_turns / n
    h = Ip * w_body
    h_hat = h / np.linalg.norm(h)
    R_ip0 = _rotation_between(h_hat, L_axis) @ axis_angle(h_hat, rng.uniform(0, 2 * math.pi))
    R_ip, _ = torque_free_rotation(Ip, w_body, i, R_ip0)  # frame times: one per second
    R_obj = R_ip @ P.T  # object (mesh) axes -> inertial
    params = {
        "principal_moments": moments.tolist(), "principal_axes": P.tolist(), "spin_about": ["minor", "", "major"][k],
        "nutation_deg": math.degrees(nut), "initial_angular_velocity_body": w_body.tolist(),
        "angular_momentum_axis_inertial": L_axis.tolist(), "angular_momentum_to_line_of_sight_deg": math.degrees(beta),
        "kinetic_energy": float(0.5 * w_body @ (Ip * w_body)), "initial_attitude": (R_ip0 @ P.T).tolist(),
        "observer_rate_deg_per_s": math.degrees(arc / max(n - 1, 1)), "observer_plane_normal": E[:, 2].tolist(),
    }
    return observer, R_obj, params


def _sun_light(
    rng: np.random.Generator, E: np.ndarray, R_obj: np.ndarray, R_ci: np.ndarray, R: np.ndarray,
    sun_phase_deg: float, light_frame: str,
) -> tuple[np.ndarray, np.ndarray]:
    """The sun [3] (inertial), ``sun_phase_deg`` from the mean line of sight e1 at a random azimuth
    about it, and the [N, 3] light directions in mesh coordinates per ``light_frame``."""
    e1, e3 = E[:, 0], E[:, 2]
    az = rng.uniform(0, 2 * math.pi)
    ph = math.radians(sun_phase_deg)
    sun = math.cos(ph) * e1 + math.sin(ph) * (math.cos(az) * np.cross(e3, e1) + math.sin(az) * e3)
    sun /= np.linalg.norm(sun)
    if light_frame == "inertial":
        light = np.einsum("nji,j->ni", R_obj, sun)  # R_obj^T sun
    elif light_frame == "object":
        light = np.broadcast_to(R_obj[0].T @ sun, (len(R), 3)).copy()
    elif light_frame == "camera":
        sun_cam = R_ci[0] @ sun  # the first view's phase geometry, kept in every view
        light = np.einsum("nji,j->ni", R, sun_cam)
    else:
        raise ValueError(f"unknown light_frame {light_frame!r}")
    return sun, light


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
    inertia: np.ndarray | None = None,
) -> Motion:
    """Poses of an observer relative to an object.

    - ``tumble``: the object spins about a fixed inertial axis at a constant rate (``tumble_turns``
      over the sequence) from a random attitude; the observer moves slowly on a great circle
      (``observer_arc_deg`` in all). The spin axis makes a random 45-90 deg angle with the mean
      line of sight, so the spin shows many sides.
    - ``torque-free``: the object tumbles freely (``inertia`` [3, 3], about ``center``, mesh axes;
      see :func:`mesh_inertia`): its initial angular velocity is ``tumble_turns`` turns per
      sequence at a random 15-30 deg nutation from the major or the minor principal axis (the
      two stable spins), the angular momentum fixed in inertial space at 45-90 deg from the line
      of sight; Euler's equations integrated by :func:`torque_free_rotation`. The observer moves
      as in ``tumble``.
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
    E = _random_frame(rng)  # e1: the mean line of sight, e3: the normal of the observer's plane
    i = np.arange(n, dtype=np.float64)
    times = i.copy()
    R_obj = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    params: dict = {"kind": kind, "seed": seed, "frames": n, "frame_interval_s": 1.0, "distance": distance}
    if kind == "tumble":
        observer, R_obj, extra = _tumble(rng, E, i, distance, tumble_turns, observer_arc_deg)
    elif kind == "orbit":
        observer, extra = _orbit(E, i, distance)
    elif kind == "flyby":
        observer, extra = _flyby(E, i, distance, flyby_half_angle_deg)
    elif kind == "torque-free":
        if inertia is None:
            raise ValueError("the torque-free trajectory needs the object's inertia tensor")
        observer, R_obj, extra = _torque_free(rng, E, i, distance, tumble_turns, observer_arc_deg, inertia)
    else:
        raise ValueError(f"unknown trajectory {kind!r}; choose tumble, torque-free, orbit or flyby")
    params.update(extra)

    R_ci = _look_at(observer, E[:, 2])  # [N, 3, 3] camera <- inertial, image-up along the plane's normal
    t_ci = -np.einsum("nij,nj->ni", R_ci, observer)
    R = R_ci @ R_obj
    t = t_ci - np.einsum("nij,j->ni", R, center)
    sun, light = _sun_light(rng, E, R_obj, R_ci, R, sun_phase_deg, light_frame)
    params.update(center=np.asarray(center).tolist())
    return Motion(R, t, times, R_obj, observer, sun, light, params)


def camera_distance(radius: float, fov_deg: float, fill: float) -> float:
    """Distance at which a sphere of ``radius`` spans ``fill`` of the image height."""
    half = math.atan(fill * math.tan(math.radians(fov_deg) / 2))
    return radius / math.sin(half)
