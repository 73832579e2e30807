"""Appearance bound to the surface: UV atlas, mip-mapped lookups, bake, fit, export (issue 33).

The pipeline, one module each, after the last remesh (topology fixed):

``atlas`` (xatlas charts, texture size from the views' pixel footprint) -> ``bake`` (texel
surface points, visibility-aware projection of the photos, push-pull fill) -> ``fit`` (Adam
through the rasterizer on frozen fragments; renders a textured mesh) -> ``export`` (GLB,
OBJ + MTL + PNG, ``appearance.pt``). ``sample`` holds the differentiable lookups.
Nothing here imports the mesh method (``studio.nds``); the renderer is ``studio.render``.
"""

from studio.texture.atlas import Atlas, face_uv_gradients, texture_size, uv_atlas
from studio.texture.bake import TexelSurface, bake_texture, push_pull, texel_surface
from studio.texture.export import (
    load_appearance,
    load_textured_mesh,
    save_appearance,
    write_textured_mesh,
)
from studio.texture.fit import (
    Appearance,
    PreparedViews,
    TexturedMesh,
    fit_texture,
    prepare_views,
    render_textured,
)
from studio.texture.sample import (
    mip_pyramid,
    sample_bilinear,
    sample_mip,
    texture_lod,
    uv_screen_jacobian,
)

__all__ = [
    "Appearance",
    "Atlas",
    "PreparedViews",
    "TexelSurface",
    "TexturedMesh",
    "bake_texture",
    "face_uv_gradients",
    "fit_texture",
    "load_appearance",
    "load_textured_mesh",
    "mip_pyramid",
    "prepare_views",
    "push_pull",
    "render_textured",
    "sample_bilinear",
    "sample_mip",
    "save_appearance",
    "texel_surface",
    "texture_lod",
    "texture_size",
    "uv_atlas",
    "uv_screen_jacobian",
    "write_textured_mesh",
]
