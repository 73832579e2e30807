"""Mesh operations: normals, topology and Laplacian, initial meshes (visual hull), remeshing, decimation."""

from studio.geometry.mesh import (
    MeshTopology,
    face_areas,
    face_cross,
    face_normals,
    mean_edge_length,
    signed_volume,
    topology_key,
    vertex_normals,
)
from studio.geometry.remesh import check_remesh, decimate, drop_unused_vertices, isotropic_remesh, safe_remesh
from studio.geometry.visual_hull import VisualHullError, load_init_mesh, sphere_mesh, visual_hull

__all__ = [
    "MeshTopology",
    "VisualHullError",
    "check_remesh",
    "decimate",
    "drop_unused_vertices",
    "face_areas",
    "face_cross",
    "face_normals",
    "isotropic_remesh",
    "load_init_mesh",
    "mean_edge_length",
    "safe_remesh",
    "signed_volume",
    "sphere_mesh",
    "topology_key",
    "vertex_normals",
    "visual_hull",
]
