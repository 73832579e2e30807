"""CUDA smoke test: the same code on ``--device cuda`` as on the CPU (skipped without CUDA).

A short reconstruction (stopped before the first remesh, so it needs no pymeshlab on the GPU
machine), a shaded render of it and a studio view (where viser is installed) on CUDA, each
compared with the same run on the CPU. Both runs are float32 (``optim.precision=fp32``) so the
comparison is of the code, not of bfloat16 rounding.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from studio.overrides import with_settings

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available on this machine")

ITERATIONS = 40  # before the first remesh of the scaled schedule below


def _run(ds, device: str):
    from studio.nds.config import preset
    from studio.nds.session import ReconstructionSession

    cfg = preset("default")
    cfg = with_settings(cfg, {"optim.iterations": 1000})
    cfg = with_settings(cfg, {"remesh.iterations": (500,)})
    cfg = with_settings(cfg, {"optim.precision": "fp32"})
    s = ReconstructionSession.from_dataset(ds, cfg, device=device, log=lambda m: None)
    for _ in range(ITERATIONS):
        s.step()
    return s


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from scene_utils import make_scene

    from studio.data import load_dataset

    root, _ = make_scene(tmp_path_factory.mktemp("scene"), n_views=12, size=64)
    ds = load_dataset(root)
    return ds, _run(ds, "cpu"), _run(ds, "cuda")


def test_reconstruction_on_cuda_follows_the_cpu_run(runs):
    ds, cpu, gpu = runs
    assert gpu.vertices.device.type == "cuda" and next(gpu.shader.parameters()).device.type == "cuda"
    assert gpu.faces.shape == cpu.faces.shape and torch.equal(gpu.faces.cpu(), cpu.faces)
    a, b = np.array(cpu.history["total"]), np.array(gpu.history["total"])
    assert np.isfinite(b).all()
    # same views, same pixel subsets (the generators are CPU generators): the curves agree closely
    assert np.abs(a - b).max() <= 0.05 * np.abs(a).max(), (a[-5:], b[-5:])
    d = (cpu.vertices - gpu.vertices.cpu()).norm(dim=-1)
    assert float(d.mean()) < 2e-3, float(d.mean())


def test_shaded_render_on_cuda_matches_the_cpu_render(runs):
    ds, cpu, gpu = runs
    cam = ds.cameras[1]
    x = cpu.render(cam, "shaded")
    y = gpu.render(cam, "shaded")
    assert (x["mask"] != y["mask"]).mean() < 0.01
    both = x["mask"] & y["mask"]
    assert np.abs(x["image"][both] - y["image"][both]).mean() < 0.02


def test_studio_view_on_cuda(runs):
    pytest.importorskip("viser")
    from net_utils import free_port

    from studio.ui import Studio, StudioOptions

    ds, cpu, gpu = runs
    st = Studio(gpu, ds, port=free_port(), options=StudioOptions(autostart=False))
    try:
        view = st.render_view(ds.cameras[2], "shaded")
    finally:
        st.stop()
    ref = cpu.render(ds.cameras[2], "shaded")
    assert view["image"].shape == ref["image"].shape
    both = view["mask"] & ref["mask"]
    assert both.mean() > 0.05
    assert np.abs(view["image"][both] - ref["image"][both]).mean() < 0.02
