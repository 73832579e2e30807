"""Motion models and the model-free motion search (issue 34).

The attitudes of the motion models against a closed-form spin and an independent integration of
a torque-free body (scipy's solve_ivp at tight tolerance; conservation of the angular momentum
in inertial space and of the kinetic energy), ``studio synth --trajectory torque-free``, and a
tiny synthetic tumble recovered end to end by the coherence search.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from studio.data.motion import (
    mesh_inertia,
    torque_free_rhs,
    torque_free_rotation,
    trajectory,
)
from studio.poses.coherence import (
    MotionSearchConfig,
    heldout_coherence,
    spin_attitudes,
    torque_free_attitudes,
    two_rate_attitudes,
)
from studio.poses.rotations import align_trajectory, geodesic_deg, pose_errors

INERTIA = np.array([1.0, 1.7, 2.3])  # triaxial: the body nutates and its rate changes


def test_spin_attitudes_match_the_closed_form():
    w = torch.tensor([0.03, -0.05, 0.08], dtype=torch.float64)
    tau = torch.arange(-5, 7, dtype=torch.float64)
    R = spin_attitudes(w, tau).numpy()
    ref = Rotation.from_rotvec(tau.numpy()[:, None] * w.numpy()[None]).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)
    # a constant-rate spin: every increment is the same rotation, about w by |w|
    rel = R[1:] @ R[:-1].transpose(0, 2, 1)
    np.testing.assert_allclose(rel, np.broadcast_to(rel[0], rel.shape), atol=1e-12)
    assert abs(math.radians(geodesic_deg(rel[0], np.eye(3))) - float(w.norm())) < 1e-12
    # two rates about the same axis add; a zero observer rate is the plain spin
    a = torch.zeros(3, dtype=torch.float64)
    np.testing.assert_allclose(two_rate_attitudes(a, w, tau).numpy(), R, atol=1e-12)
    np.testing.assert_allclose(two_rate_attitudes(0.5 * w, 0.5 * w, tau).numpy(), R, atol=1e-12)


def _solve_ivp_attitude(inertia, w0, R0, times):
    from studio.data.motion import matrix_to_quat, quat_to_matrix

    x0 = np.concatenate([matrix_to_quat(R0), w0])
    sol = solve_ivp(lambda _t, x: torque_free_rhs(x, inertia), (times[0], times[-1]), x0, t_eval=times,
                    method="DOP853", rtol=1e-12, atol=1e-12)
    q = sol.y[:4].T
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True)), sol.y[4:].T


def test_torque_free_body_conserves_momentum_and_energy_and_matches_solve_ivp():
    R0 = Rotation.random(random_state=2).as_matrix()
    w0 = np.array([0.02, 0.1, 0.03])  # near the intermediate axis: a large, fast-changing tumble
    times = np.arange(0.0, 60.0)
    R, w = torque_free_rotation(INERTIA, w0, times, R0)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    L = np.einsum("nij,nj->ni", R, INERTIA * w)  # angular momentum, inertial frame
    np.testing.assert_allclose(L, np.broadcast_to(L[0], L.shape), atol=1e-9 * np.linalg.norm(L[0]))
    T = 0.5 * (INERTIA * w * w).sum(1)
    np.testing.assert_allclose(T, T[0], rtol=1e-9)
    cos = w[0] @ w[-1] / np.linalg.norm(w[0]) / np.linalg.norm(w[-1])
    assert math.degrees(math.acos(cos)) > 30  # the body's rate turns in the body: no disguised constant spin
    R_ref, w_ref = _solve_ivp_attitude(INERTIA, w0, R0, times)
    assert geodesic_deg(R, R_ref).max() < 1e-6
    np.testing.assert_allclose(w, w_ref, atol=1e-9)
    # batched, and integrated backwards from the middle (what the search does)
    tau = times - 30
    Rm = torque_free_attitudes(R[30][None], w[30][None], (INERTIA[1:] / INERTIA[0])[None] * np.ones((1, 2)), tau)[0]
    assert geodesic_deg(Rm, R).max() < 1e-6


def test_torque_free_trajectory_precesses_about_a_fixed_angular_momentum():
    box = trimesh.creation.box((1.0, 2.0, 4.0))
    center, inertia, used = mesh_inertia(box.vertices, box.faces)
    assert used == "mesh"
    np.testing.assert_allclose(center, 0, atol=1e-12)
    np.testing.assert_allclose(inertia, np.diag([20.0, 17.0, 5.0]) * 8 / 12, rtol=1e-9)  # m (b^2 + c^2) / 12, m = 8
    open_sheet = trimesh.Trimesh(box.vertices, box.faces[:-2])
    assert mesh_inertia(open_sheet.vertices, open_sheet.faces)[2] == "convex hull"
    m = trajectory("torque-free", 40, center, 20.0, seed=4, inertia=inertia)
    R_obj = m.R_inertial_object
    P = np.asarray(m.params["principal_axes"])
    moments = np.asarray(m.params["principal_moments"])
    # body rates from the attitude increments, then L = R_obj P I P^T w_body in inertial space
    rel = np.einsum("nji,njk->nik", R_obj[:-1], R_obj[1:])  # body-frame increments
    w_obj = Rotation.from_matrix(rel).as_rotvec()  # the rate at mid-frame (to second order), object axes
    R_mid = R_obj[:-1] @ Rotation.from_rotvec(w_obj / 2).as_matrix()
    L = np.einsum("nij,jk,nk->ni", R_mid, inertia, w_obj)
    L_hat = L / np.linalg.norm(L, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(L_hat @ np.asarray(m.params["angular_momentum_axis_inertial"]), -1, 1))).max() < 0.5
    # it precesses: the rotation axis circles the fixed angular momentum, at the nutation angle
    w_in = np.einsum("nij,nj->ni", R_mid, w_obj)
    w_in /= np.linalg.norm(w_in, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(w_in @ w_in[0], -1, 1))).max() > 20.0
    nut = np.degrees(np.arccos(np.clip(w_in @ L_hat[0], -1, 1)))
    assert 5 < nut.min() and nut.max() < 60
    assert moments.shape == (3,) and np.linalg.det(P) > 0


def _l_shape() -> trimesh.Trimesh:
    """A simple asymmetric solid: a bar, a plate on one side and a knob (no symmetry axis)."""
    parts = [trimesh.creation.box((0.6, 0.6, 2.4)),
             trimesh.creation.box((1.8, 0.15, 0.9), transform=trimesh.transformations.translation_matrix([1.1, 0, 0.5])),
             trimesh.creation.box((0.5, 0.9, 0.5), transform=trimesh.transformations.translation_matrix([0, 0.7, -0.9]))]
    return trimesh.util.concatenate(parts)


@pytest.fixture(scope="module")
def tiny_tumble(tmp_path_factory):
    from studio.data.synth import SynthConfig, synthesize

    d = tmp_path_factory.mktemp("tiny_tumble")
    _l_shape().export(d / "shape.ply")
    return synthesize(SynthConfig(mesh=d / "shape.ply", out=d / "data", views=24, resolution=64, supersample=2, seed=2))


def test_tiny_tumble_is_recovered_end_to_end_by_the_motion_search(tiny_tumble):
    from studio.cameras import intrinsics_from_fov
    from studio.poses import fit_preset, recover_poses
    from studio.poses.views import load_views

    seq = load_views(tiny_tumble)
    N, H, W = seq.masks.shape
    K = intrinsics_from_fov(25.0, W, H)[None].expand(N, 3, 3).float()
    cfg = fit_preset("fast")
    cfg.refine.resolutions, cfg.refine.steps = (32, 64), 40
    motion = MotionSearchConfig(paths="motion", first_spacing_deg=3.0, max_rate_deg=24.0, keep=12, torque_free=False)
    res = recover_poses(seq.masks, K, cfg, log=lambda m: None, motion=motion)
    tr = seq.truth
    err = pose_errors(res.R, res.t, tr.R, tr.t, align_trajectory(res.R, res.t, tr.R, tr.t), tr.object_center)
    # 64 px, 24 views and the fast settings: a few degrees (the benchmark's 256 px reach 2)
    assert err["rotation_error_deg"]["mean_geodesic"] < 6.0, err["rotation_error_deg"]
    assert err["translation_error_pct"]["mean"] < 6.0, err["translation_error_pct"]
    assert res.evidence["chosen"] == "motion" and res.evidence["final"] > 0.9
    # the evidence tells the truth from a wrong trajectory: the same cameras, time reversed
    wrong = heldout_coherence(seq.masks, K, res.R[::-1].copy(), res.t[::-1].copy())["heldout"]
    assert wrong < res.evidence["final"] - 0.05, (wrong, res.evidence)
