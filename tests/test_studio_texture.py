"""The texture stage in the studio: the runner's trainer textures the final mesh after the
polish, the autosaved run folder holds ``mesh.glb``, the "textured mesh" view mode sends it to
the browsers as a GLB node, and a finished run folder opened for inspection shows its own."""

from __future__ import annotations

import pytest

pytest.importorskip("viser")

import trimesh  # noqa: E402

from conftest import wait_until  # noqa: E402
from net_utils import free_port  # noqa: E402
from studio.nds.config import preset  # noqa: E402
from studio.nds.session import ReconstructionSession  # noqa: E402
from studio.runfolder import RunFolder  # noqa: E402
from studio.ui import Studio, StudioOptions  # noqa: E402
from studio.ui.demo import sphere_dataset  # noqa: E402
from studio.overrides import with_settings


def _session(ds) -> ReconstructionSession:
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "sphere"})
    cfg = with_settings(cfg, {"init.sphere_subdivisions": 2})
    cfg = with_settings(cfg, {"optim.iterations": 20})
    cfg = with_settings(cfg, {"remesh.iterations": ()})
    cfg = with_settings(cfg, {"polish.steps": 5, "polish.batch": 2048, "polish.epochs": 0.0})
    cfg = with_settings(cfg, {"texture.steps": 20})
    return ReconstructionSession.from_dataset(ds, cfg)


def test_the_studio_textures_the_final_mesh_and_shows_it(tmp_path):
    ds = sphere_dataset(n_views=8, size=48, holdout=4, root=tmp_path / "sphere")
    opts = StudioOptions(autostart=True, eval_every=0, gui_hz=20.0, plot_seconds=0.05)
    run_dir = tmp_path / "run"
    st = Studio(_session(ds), ds, port=free_port(), options=opts, run_dir=run_dir, autosave=True).start()
    try:
        assert "textured mesh" in st.panels.view.mode.options
        wait_until(lambda: st.runner.state == "completed", timeout=300, what="training, polish and texture completed")
        assert st.runner.trainer.textured is not None and st.runner.trainer.textured[0] is not None
        glb = RunFolder(run_dir).path(RunFolder.GLB)
        assert glb.is_file()  # the autosave holds the textured mesh
        loaded = trimesh.load(glb)
        mesh = next(iter(loaded.geometry.values())) if isinstance(loaded, trimesh.Scene) else loaded
        assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
        # the view mode: the textured node is sent and shown, the plain mesh node hidden
        st.panels.view.mode.value = "textured mesh"
        st.panels.view.style_mesh()
        wait_until(lambda: st.scene.textured is not None, timeout=60, what="the textured node")
        assert st.scene.textured.visible and not st.scene.mesh_visible
        key, data = st.textured_glb()
        assert data[:4] == b"glTF"
        st.panels.view.mode.value = "neural shading"  # the toggle back to the neural view
        st.panels.view.style_mesh()
        assert not st.scene.textured.visible
        # "Save run" elsewhere carries the texture too
        out = st.save_run(tmp_path / "runs" / "saved")
        assert RunFolder(out).path(RunFolder.GLB).is_file()
    finally:
        st.stop()
    assert st.errors == [], st.errors

    # a finished run folder opened for inspection shows its own mesh.glb
    st2 = Studio(_session(ds), ds, port=free_port(), options=StudioOptions(autostart=False, eval_every=0),
                 run_dir=run_dir, training=False).start()
    try:
        key, data = st2.textured_glb()
        assert key[0] == "file" and data == glb.read_bytes()
        st2.show_textured(True)
        assert st2.scene.textured is not None and st2.scene.textured.visible
    finally:
        st2.stop()
