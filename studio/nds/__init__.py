"""Neural Deferred Shading (Worchel et al., CVPR 2022): the mesh method, a module per stage.

data (``studio.data``) -> initial mesh (``studio.geometry.visual_hull``) -> optimization
(:mod:`studio.nds.session`: mask, shading, Laplacian and normal-consistency losses in
:mod:`studio.nds.losses`, the neural shader in :mod:`studio.nds.shader`) -> coarse-to-fine
remeshing (``studio.geometry.remesh``) -> the shader polish on the final mesh
(:mod:`studio.nds.polish`) -> what renders the result (:mod:`studio.nds.snapshot`).
Settings and presets: :mod:`studio.nds.config`. The loop that drives a session into a run
folder is the method-neutral ``studio.trainer``.
"""
