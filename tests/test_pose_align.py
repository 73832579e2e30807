"""Test-time camera alignment (``studio.nds.pose_align``): a camera knocked off by a known
rotation and shift is pulled back onto the one that rendered the photo, through a frozen mesh
and shader; a camera already right stays put. Scored by what a held-out PSNR sees: where the
surface lands in the image (the mesh's vertices projected by both cameras, in pixels), since a
small object's image barely tells a turn of the camera from a sideways shift."""

from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from studio.cameras import Cameras
from studio.nds.pose_align import AlignConfig, align_camera
from studio.nds.shader import NeuralShader, ShaderConfig
from studio.nds.snapshot import RenderSnapshot
from studio.normalization import Normalization


def _scene(size: int = 64):
    """A frozen snapshot (a bumpy sphere, a random shader with a fine positional encoding: a
    textured surface) and a world camera looking at it from about 3.5 units."""
    torch.manual_seed(0)
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    V = torch.tensor(mesh.vertices, dtype=torch.float32)
    V = V * (1 + 0.1 * torch.sin(3 * V[:, :1]) * torch.cos(2 * V[:, 1:2]))
    F = torch.tensor(mesh.faces, dtype=torch.int64)
    shader = NeuralShader(ShaderConfig(num_frequencies=6, hidden_features=64, hidden_layers=2)).eval()
    norm = Normalization(torch.tensor([0.5, -0.2, 0.1]), 1.3)  # world = 1.3 * normalized + centre
    snap = RenderSnapshot(V, F, shader, norm, "fp32")
    K = torch.tensor([[[90.0, 0, 31.5], [0, 90.0, 31.5], [0, 0, 1]]])
    eye = norm.center + 1.3 * torch.tensor([2.0, 1.5, 2.2])
    cam = Cameras.look_at(eye, norm.center, torch.tensor([0.0, 0.0, 1.0]), K, size, size)
    return snap, cam


def _knocked(cam: Cameras, deg: float, shift: float, seed: int = 1) -> Cameras:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    Rk = torch.tensor(Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(deg)).as_matrix(), dtype=torch.float32)
    d = torch.tensor(rng.normal(size=3), dtype=torch.float32)
    return Cameras(cam.K, Rk @ cam.R, (Rk @ cam.t[0])[None] + shift * d / d.norm(), cam.width, cam.height)


def _pixel_error(snap: RenderSnapshot, a: Cameras, b: Cameras) -> float:
    """Mean distance (px) between the mesh's vertices projected by cameras ``a`` and ``b``."""
    V = snap.norm.to_world(snap.vertices)
    return float((a.project(V)[0][0] - b.project(V)[0][0]).norm(dim=-1).mean())


def test_a_knocked_camera_is_pulled_back():
    snap, cam = _scene()
    truth = snap.render(cam)
    off = _knocked(cam, deg=1.5, shift=0.05)
    e0 = _pixel_error(snap, off, cam)
    assert e0 > 1.0
    aligned, info = align_camera(snap, off, torch.tensor(truth["image"]), torch.tensor(truth["mask"]), cfg=AlignConfig())
    e1 = _pixel_error(snap, aligned, cam)
    assert info["loss_end"] < 0.5 * info["loss_start"]
    assert e1 < 0.25 * e0, (e0, e1)  # measured: 1.27 px -> 0.13
    assert 0.5 < info["rotation_deg"] < 3.0  # the reported correction is about the knock (1.5 deg)


def test_the_right_camera_stays_put():
    snap, cam = _scene()
    truth = snap.render(cam)
    aligned, info = align_camera(snap, cam, torch.tensor(truth["image"]), torch.tensor(truth["mask"]),
                                 cfg=AlignConfig(steps=40))
    assert _pixel_error(snap, aligned, cam) < 0.05
    assert info["loss_end"] <= info["loss_start"]
