"""The studio's first view frames the object on every kind of capture: the whole object (its
first mesh, the visual hull) in view and large, and no training camera (frustum and thumbnail) between the eye and the
object. Checked geometrically on the real data where it is present (a screenshot check on DTU
is in test_browser.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from studio.data import load_dataset
from studio.geometry import visual_hull
from studio.ui.scene import object_sphere, overview_view, scene_frame

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _datasets():
    cases = [("dtu_scan65_400", 0.375), ("dtu_scan24_400", 0.375), ("nerf_synthetic_lego_400", 0.0)]
    out = [pytest.param(DATA / name, off, id=name,
                        marks=pytest.mark.skipif(not (DATA / name).is_dir(), reason=f"{DATA / name} not present"))
           for name, off in cases]
    out.append(pytest.param(None, 0.0, id="default-satellite"))
    return out


def _look_at(eye, target, up):
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)  # image down
    return np.stack([r, d, f])  # rows: camera x (right), y (down), z (forward)


@pytest.mark.parametrize("root,offset", _datasets())
def test_first_view_frames_the_object_without_a_frustum_in_front(root, offset):
    if root is None:
        from studio.data.default_scene import default_scene

        root = default_scene()
    ds = load_dataset(root, downscale=2.0, pixel_offset=offset)
    fr = scene_frame(ds)
    V, _ = visual_hull(ds.cameras, ds.masks, ds.bbox, 32)  # the studio's first mesh
    V = V.numpy()
    center, radius = object_sphere(V)
    centers = ds.cameras.centers.double().numpy()
    clearance = 1.5 * 0.08 * fr["camera_distance"]  # the studio's: 1.5 frustum sizes
    eye, fov = overview_view(centers, center, fr["up"], radius, float(ds.cameras.fov_y[0]), clearance=clearance)
    assert fov <= math.radians(75.0) + 1e-9
    R = _look_at(eye, center, fr["up"])
    # the object's box corners, projected with the browser's camera (square canvas)
    lo, hi = V.min(0), V.max(0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pc = (corners - eye) @ R.T
    assert (pc[:, 2] > 0).all(), "part of the box is behind the eye"
    t = math.tan(fov / 2)
    u, v = pc[:, 0] / pc[:, 2] / t, pc[:, 1] / pc[:, 2] / t  # -1..1 across the view
    span = max(u.max() - u.min(), v.max() - v.min()) / 2
    print(f"measured: {Path(root).name}: fov {math.degrees(fov):.0f} deg, box spans {span:.2f} of the view; |u|,|v| max {max(abs(u).max(), abs(v).max()):.2f}")
    assert max(abs(u).max(), abs(v).max()) <= 1.0, "the object does not fit the first view"
    assert span >= 0.4, "the object is small in the first view"
    # no camera between the eye and the object: none nearer than the object's far side
    # inside the cone the object subtends
    dist_obj = np.linalg.norm(center - eye)
    cone = math.asin(min(1.0, radius / dist_obj))
    for i, c in enumerate(centers):
        d = c - eye
        z = d @ R[2]
        if z <= 0:
            continue
        angle = math.acos(min(1.0, z / np.linalg.norm(d)))
        assert not (angle < cone and z < dist_obj), f"camera {i} stands between the eye and the object"
