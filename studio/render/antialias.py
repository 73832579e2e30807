"""Analytic silhouette antialiasing with gradients to vertex positions.

For every pair of horizontally or vertically adjacent pixels whose visible faces differ, the
front face's edge that separates the two pixel centres is located analytically, and the
colours are blended by how far into the neighbouring pixel that edge lies (a 1-D box filter,
as nvdiffrast's ``antialias``). The crossing point is a differentiable function of the
edge's clip-space vertices, so a loss on the antialiased image moves silhouette vertices.

Which edge: a pair is processed in the direction more perpendicular to the edge (horizontal
pairs for steep edges, vertical pairs for flat ones) so that every edge is counted once.
nvdiffrast only takes topological silhouette edges, which misses edges whose triangle covers
no pixel centre; on dense smooth meshes that recovered 3-50% of the true silhouette gradient
(REFERENCE.md, pitfall 2). Here, against background, the front face's exit edge is taken
whether or not it is the topological silhouette (the "relaxed" variant, 85-99% there).
Between two faces (an occlusion boundary inside the silhouette) the edge must be a
silhouette edge, decided with the face adjacency when it is given (``face_neighbors``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from studio.render.rasterize import Fragments

_MAX_WALK = 8  # faces crossed between two pixel centres before giving up (dense meshes: 1-3)


def face_neighbors(tri: Tensor) -> Tensor:
    """[F, 3] the face across the edge opposite each corner (-1 on boundary / non-manifold edges)."""
    tri = tri.long()
    F = tri.shape[0]
    # edge opposite corner i joins corners i+1 and i+2
    a = tri[:, [1, 2, 0]].reshape(-1)
    b = tri[:, [2, 0, 1]].reshape(-1)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    key = lo * (int(tri.max()) + 1 if F else 1) + hi
    order = torch.argsort(key)
    ks = key[order]
    nb = torch.full((3 * F,), -1, dtype=torch.long, device=tri.device)
    n = len(ks)
    if n > 1:
        eq = ks[1:] == ks[:-1]  # eq[i]: half-edges i and i+1 share an edge
        prev_eq = torch.cat([eq.new_zeros(1), eq[:-1]])
        next_eq = torch.cat([eq[1:], eq.new_zeros(1)])
        pair = eq & ~prev_eq & ~next_eq  # exactly two half-edges: a manifold edge
        i = pair.nonzero()[:, 0]
        h0, h1 = order[i], order[i + 1]
        nb[h0] = h1 // 3
        nb[h1] = h0 // 3
    return nb.reshape(F, 3)


def _screen(v: Tensor, H: int, W: int) -> Tensor:
    """Clip [..., 4] -> pixel coordinates [..., 2]."""
    w = v[..., 3:4]
    return torch.cat([(v[..., 0:1] / w + 1) * (0.5 * W) - 0.5, (v[..., 1:2] / w + 1) * (0.5 * H) - 0.5], -1)


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def antialias(
    color: Tensor,
    frags: Fragments,
    pos: Tensor,
    tri: Tensor,
    neighbors: Tensor | None = None,
) -> Tensor:
    """Antialias silhouette and occlusion edges of an image.

    Args:
        color: [B, H, W, C] image to antialias (e.g. coverage, shaded colour).
        frags: the ``rasterize`` output that produced ``color``.
        pos: [B, V, 4] clip-space positions given to ``rasterize`` (gradients flow here).
        tri: [F, 3] faces.
        neighbors: [F, 3] from ``face_neighbors``; when None only edges against background
            are antialiased.

    Returns:
        [B, H, W, C] antialiased image.
    """
    if pos.dim() == 2:
        pos = pos[None]
    tri = tri.long()
    B, H, W, C = color.shape
    assert (B, H, W) == tuple(frags.tri_id.shape), (color.shape, frags.tri_id.shape)
    T = frags.tri_id.reshape(-1)
    depth = frags.depth.detach().reshape(-1) if neighbors is not None else None
    idx = torch.arange(B * H * W, device=color.device).reshape(B, H, W)

    pa_list, pb_list, horiz_list = [], [], []
    for horizontal in (True, False):
        if horizontal:
            a, b = idx[:, :, :-1].reshape(-1), idx[:, :, 1:].reshape(-1)
        else:
            a, b = idx[:, :-1, :].reshape(-1), idx[:, 1:, :].reshape(-1)
        ta, tb = T[a], T[b]
        diff = ta != tb
        if neighbors is None:
            diff &= (ta < 0) | (tb < 0)
        a, b = a[diff], b[diff]
        pa_list.append(a)
        pb_list.append(b)
        horiz_list.append(torch.full_like(a, int(horizontal), dtype=torch.bool))
    pa, pb, horiz = torch.cat(pa_list), torch.cat(pb_list), torch.cat(horiz_list)
    # where both colours are equal, blending changes nothing and has no gradient (e.g. a
    # coverage mask between two faces): skip those pairs
    flat_d = color.detach().reshape(-1, C)
    differs = (flat_d.index_select(0, pa) != flat_d.index_select(0, pb)).any(-1)
    pa, pb, horiz = pa[differs], pb[differs], horiz[differs]
    if len(pa) == 0:
        return color

    ta, tb = T[pa], T[pb]
    if depth is None:
        front_a = tb < 0
    else:
        front_a = (tb < 0) | ((ta >= 0) & (depth[pa] < depth[pb]))
    p = torch.where(front_a, pa, pb)
    q = torch.where(front_a, pb, pa)
    fp = T[p]
    view = p // (H * W)
    rem = p % (H * W)
    prow, pcol = (rem // W).to(pos.dtype), (rem % W).to(pos.dtype)
    sign = torch.where(front_a, 1.0, -1.0).to(pos.dtype)  # q - p along the axis
    dirx = torch.where(horiz, sign, torch.zeros_like(sign))
    diry = torch.where(horiz, torch.zeros_like(sign), sign)
    dvec = torch.stack([dirx, diry], -1)  # [K, 2]
    pxy = torch.stack([pcol, prow], -1)

    Vn = pos.shape[1]
    pos_flat = pos.reshape(-1, 4)

    def corners(faces: Tensor) -> Tensor:  # [K] faces -> [K, 3, 4] clip vertices in their view
        i = (tri.index_select(0, faces) + (view * Vn)[:, None]).reshape(-1)
        return pos_flat.index_select(0, i).reshape(-1, 3, 4)

    def exit_edge(faces: Tensor, v: Tensor):
        """Where the ray p -> q leaves each face: edge functions at p, their rate along the ray."""
        s = _screen(v, H, W)  # [K, 3, 2]
        sj, sk = s[:, [1, 2, 0]], s[:, [2, 0, 1]]
        e = _cross(sj - pxy[:, None], sk - pxy[:, None])  # [K, 3] edge functions at p
        de = _cross(dvec[:, None].expand_as(sj), sj - sk)  # their derivative along p -> q
        area = e.sum(-1)
        return e, de, area, sk - sj

    with torch.no_grad():
        # Walk from the front face along p -> q through faces of the same orientation until a
        # silhouette edge (boundary, or the neighbour faces the other way) is crossed.
        s0 = _screen(corners(fp), H, W)
        ref_sign = torch.sign(_cross(s0[:, 1] - s0[:, 0], s0[:, 2] - s0[:, 0]))
        fin_face, fin_k, fin_t = fp.clone(), torch.zeros_like(fp), torch.full_like(pcol, float("inf"))
        ev_fin = torch.zeros(len(fp), 2, dtype=pos.dtype, device=pos.device)
        steps = _MAX_WALK if neighbors is not None else 1
        act = torch.arange(len(fp), device=fp.device)  # pairs still walking
        face = fp
        all_view, all_pxy, all_dvec = view, pxy, dvec
        for step in range(steps):
            view, pxy, dvec = all_view[act], all_pxy[act], all_dvec[act]
            v = corners(face)
            e, de, area, ev = exit_edge(face, v)
            leaving = (de / area[:, None]) < 0
            t_edge = torch.where(leaving, -e / de, torch.full_like(e, float("inf")))
            t_min, k = t_edge.min(-1)
            good = (v[..., 3] > 0).all(-1) & (area.abs() > 1e-12)
            if neighbors is None or step == steps - 1:
                stop = torch.ones_like(good)
            else:
                nb = neighbors[face, k]
                vn = corners(nb.clamp(min=0))
                sn = _screen(vn, H, W)
                an = _cross(sn[:, 1] - sn[:, 0], sn[:, 2] - sn[:, 0])
                stop = (nb < 0) | (torch.sign(an) != ref_sign[act]) | (vn[..., 3] <= 0).any(-1) | (t_min > 1) | ~good
            done = act[stop]
            fin_face[done] = face[stop]
            fin_k[done] = k[stop]
            fin_t[done] = torch.where(good[stop], t_min[stop], torch.full_like(t_min[stop], float("inf")))
            ev_fin[done] = ev.gather(1, k[:, None, None].expand(-1, 1, 2))[:, 0][stop]
            go = ~stop
            if not go.any():
                break
            face = neighbors[face[go], k[go]]
            act = act[go]
        view, pxy, dvec = all_view, all_pxy, all_dvec
        ok = torch.isfinite(fin_t) & (fin_t >= 0) & (fin_t <= 1)
        steep = ev_fin[:, 1].abs() >= ev_fin[:, 0].abs()
        ok &= torch.where(horiz, steep, ~steep)

    sel = ok.nonzero()[:, 0]
    if len(sel) == 0:
        return color
    # the crossing point, now with gradients to the crossing edge's vertices
    view, pxy, dvec = view[sel], pxy[sel], dvec[sel]
    fs, ks = fin_face[sel], fin_k[sel]
    e, de, _, _ = exit_edge(fs, corners(fs))
    t_star = -(e.gather(1, ks[:, None]) / de.gather(1, ks[:, None]))[:, 0]
    flat = color.reshape(-1, C)
    cp, cq = flat.index_select(0, p[sel]), flat.index_select(0, q[sel])
    alpha = (t_star - 0.5).to(color.dtype)[:, None]
    into_q = alpha > 0
    # edge inside q's pixel: q gains coverage alpha of p's colour; else p loses -alpha
    target = torch.where(into_q[:, 0], q[sel], p[sel])
    delta = torch.where(into_q, alpha * (cp - cq), (-alpha) * (cq - cp))
    out = flat.index_add(0, target, delta)
    return out.reshape(B, H, W, C)
