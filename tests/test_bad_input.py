"""Corrupted datasets, tried systematically: a clear one-line message, exit code 2, nothing written.

Hypothesis draws a corruption and a victim view; every case must end in ``error: ...`` naming
the offending file (or, for a wrong camera convention, the views and the likely cause) and
leave the output folder absent.
"""

from __future__ import annotations

import io
import shutil
from contextlib import redirect_stderr
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from scene_utils import make_scene
from studio.cli import Reconstruct, run_command

CORRUPTIONS = [
    "truncate_png",
    "not_a_png",
    "wrong_size",
    "nan_camera",
    "missing_k",
    "missing_t",
    "bad_rotation",
    "empty_masks",
    "camera_to_world_convention",
    "bbox_far_away",
    "bbox_malformed",
]


@pytest.fixture(scope="module")
def clean_scene(tmp_path_factory):
    root, _ = make_scene(tmp_path_factory.mktemp("clean") / "scene", n_views=6, size=32)
    return root


def corrupt(root: Path, kind: str, view: int) -> str:
    """Apply one corruption; return the text the error message must contain."""
    v = root / "views"
    png = v / f"{view:03d}.png"
    if kind == "truncate_png":
        data = png.read_bytes()
        png.write_bytes(data[: len(data) // 3])
        return png.name
    if kind == "not_a_png":
        png.write_text("this is not an image")
        return png.name
    if kind == "wrong_size":
        import imageio.v3 as iio

        iio.imwrite(png, np.zeros((20, 24, 4), np.uint8))
        return png.name
    if kind == "nan_camera":
        k = np.loadtxt(v / f"{view:03d}_k.txt")
        k[0, 0] = np.nan
        np.savetxt(v / f"{view:03d}_k.txt", k)
        return f"{view:03d}_k.txt"
    if kind == "missing_k":
        (v / f"{view:03d}_k.txt").unlink()
        return f"{view:03d}"
    if kind == "missing_t":
        (v / f"{view:03d}_t.txt").unlink()
        return f"{view:03d}"
    if kind == "bad_rotation":
        np.savetxt(v / f"{view:03d}_r.txt", np.eye(3) * 2)
        return f"{view:03d}_r.txt"
    if kind == "empty_masks":
        import imageio.v3 as iio

        for p in sorted(v.glob("*.png")):
            a = iio.imread(p)
            a[..., 3] = 0
            iio.imwrite(p, a)
        return "empty"
    if kind == "camera_to_world_convention":
        # a common mistake: writing camera-to-world R and the centre instead of R_cw, t
        for i in range(len(list(v.glob("*.png")))):
            R = np.loadtxt(v / f"{i:03d}_r.txt")
            t = np.loadtxt(v / f"{i:03d}_t.txt")
            np.savetxt(v / f"{i:03d}_r.txt", R.T)
            np.savetxt(v / f"{i:03d}_t.txt", -R.T @ t * -1)
        return "convention"
    if kind == "bbox_far_away":
        np.savetxt(root / "bbox.txt", np.array([[100.0, 100, 100], [101, 101, 101]]))
        return "bbox"
    if kind == "bbox_malformed":
        (root / "bbox.txt").write_text("1 2 3\n")
        return "bbox.txt"
    raise AssertionError(kind)


@settings(max_examples=len(CORRUPTIONS) + 6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(CORRUPTIONS), view=st.integers(0, 5))
def test_every_corruption_gives_a_clear_error_and_writes_nothing(clean_scene, tmp_path_factory, kind, view):
    work = tmp_path_factory.mktemp("bad")
    root = work / "scene"
    shutil.copytree(clean_scene, root)
    expect = corrupt(root, kind, view)
    out = work / "out"
    err = io.StringIO()
    with redirect_stderr(err):
        rc = run_command(Reconstruct(data=root, out=out, iterations=2, hull_resolution=16))
    msg = err.getvalue().strip()
    assert rc == 2, (kind, msg)
    assert msg.startswith("error:") and "\n" not in msg, (kind, msg)
    assert "Traceback" not in msg
    assert expect.lower() in msg.lower(), (kind, expect, msg)
    assert not out.exists(), f"{kind}: the output folder was written"


def test_cli_set_overrides_the_preset_and_a_bad_one_is_a_one_line_error(clean_scene, tmp_path):
    cfg = Reconstruct(data=clean_scene, set=("weights.laplacian=20", "shader.encoding=gaussian")).config()
    assert cfg.weights.laplacian == 20.0 and cfg.shader.encoding == "gaussian"
    out = tmp_path / "out"
    err = io.StringIO()
    with redirect_stderr(err):
        rc = run_command(Reconstruct(data=clean_scene, out=out, iterations=2, set=("shader.width=3",)))
    msg = err.getvalue().strip()
    assert rc == 2 and msg.startswith("error: --set") and "shader.width" in msg and "\n" not in msg, msg
    assert not out.exists()
