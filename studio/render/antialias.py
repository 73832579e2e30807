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
    """2-D cross product of [..., 2] vectors -> [...]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _corner_rows(tri: Tensor, faces: Tensor, view: Tensor, Vn: int) -> Tensor:
    """[K * 3] rows of a [B * V, ...] per-vertex array holding the corners of ``faces`` [K] in ``view`` [K]."""
    return (tri.index_select(0, faces) + (view * Vn)[:, None]).reshape(-1)


def _exit_edge(s: Tensor, pxy: Tensor, dvec: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Where the ray p -> q leaves each face of screen corners ``s`` [K, 3, 2].

    Args:
        s: [K, 3, 2] corners in pixels; pxy: [K, 2] pixel centre p; dvec: [K, 2] the step p -> q.

    Returns:
        The edge functions at p [K, 3], their rate along the ray [K, 3], the face's doubled
        signed area [K] and the edges [K, 3, 2] (edge i is opposite corner i).
    """
    sj, sk = s[:, [1, 2, 0]], s[:, [2, 0, 1]]
    e = _cross(sj - pxy[:, None], sk - pxy[:, None])  # [K, 3] edge functions at p
    de = _cross(dvec[:, None].expand_as(sj), sj - sk)  # their derivative along p -> q
    return e, de, e.sum(-1), sk - sj


def _edge_pairs(tid: Tensor, col: Tensor, background_only: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Neighbouring pixels to blend: flat indices a, b [K] into ``B * H * W`` and [K] bool horizontal.

    Pairs whose faces differ (one of them background when ``background_only``) and whose
    colours differ (where both colours are equal, blending changes nothing and has no gradient,
    e.g. a coverage mask between two faces). Shifted views of the images ``tid`` [B, H, W] and
    ``col`` [B, H, W, C], not gathers: one boolean selection per direction.
    """
    B, H, W = tid.shape
    idx = torch.arange(B * H * W, device=col.device).reshape(B, H, W)
    pa_list, pb_list, horiz_list = [], [], []
    for horizontal in (True, False):
        sa = (slice(None), slice(None), slice(None, -1)) if horizontal else (slice(None), slice(None, -1))
        sb = (slice(None), slice(None), slice(1, None)) if horizontal else (slice(None), slice(1, None))
        ta, tb = tid[sa], tid[sb]
        diff = ta != tb
        if background_only:
            diff &= (ta < 0) | (tb < 0)
        diff &= (col[sa] != col[sb]).any(-1)
        a, b = idx[sa][diff], idx[sb][diff]
        pa_list.append(a)
        pb_list.append(b)
        horiz_list.append(torch.full_like(a, int(horizontal), dtype=torch.bool))
    return torch.cat(pa_list), torch.cat(pb_list), torch.cat(horiz_list)


def _front_pixels(
    T: Tensor, depth: Tensor | None, pa: Tensor, pb: Tensor, horiz: Tensor, H: int, W: int, dtype: torch.dtype
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Each pair [K] from its front pixel p (a face; the nearer one when ``depth`` [B * H * W] is given).

    Returns:
        p, q [K] flat pixel indices (front, other), the view [K], p's centre pxy [K, 2] in pixels
        (x = column) and the unit step p -> q, dvec [K, 2].
    """
    ta, tb = T.index_select(0, pa), T.index_select(0, pb)
    if depth is None:
        front_a = tb < 0
    else:
        front_a = (tb < 0) | ((ta >= 0) & (depth.index_select(0, pa) < depth.index_select(0, pb)))
    p = torch.where(front_a, pa, pb)
    q = torch.where(front_a, pb, pa)
    view = p // (H * W)
    rem = p % (H * W)
    prow, pcol = (rem // W).to(dtype), (rem % W).to(dtype)
    sign = torch.where(front_a, 1.0, -1.0).to(dtype)  # q - p along the axis
    zero = torch.zeros_like(sign)
    dvec = torch.stack([torch.where(horiz, sign, zero), torch.where(horiz, zero, sign)], -1)  # [K, 2]
    pxy = torch.stack([pcol, prow], -1)
    return p, q, view, pxy, dvec


def _screen_corners(
    scr: Tensor, w_ok: Tensor, tri: Tensor, faces: Tensor, view: Tensor, Vn: int
) -> tuple[Tensor, Tensor]:
    """Screen corners [K, 3, 2] of ``faces`` [K] in ``view`` [K], and [K] whether all lie in front (w > 0)."""
    i = _corner_rows(tri, faces, view, Vn)
    return scr.index_select(0, i).reshape(-1, 3, 2), w_ok.index_select(0, i).reshape(-1, 3).all(-1)


def _leave_face(s: Tensor, s_ok: Tensor, pxy: Tensor, dvec: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The exit of the ray p -> q from faces ``s`` [K, 3, 2]: its parameter t [K] (inf: none), the edge
    k [K], whether the face is usable [K] (in front, not degenerate), and the edges [K, 3, 2]."""
    e, de, area, ev = _exit_edge(s, pxy, dvec)
    leaving = (de / area[:, None]) < 0
    t_edge = torch.where(leaving, -e / de, torch.full_like(e, float("inf")))
    t_min, k = t_edge.min(-1)
    good = s_ok & (area.abs() > 1e-12)
    return t_min, k, good, ev


def _walk_to_silhouette(
    pos: Tensor, tri: Tensor, neighbors: Tensor | None, fp: Tensor, view: Tensor, pxy: Tensor, dvec: Tensor,
    horiz: Tensor, H: int, W: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The silhouette edge that each pair's ray p -> q crosses (no autograd).

    Walks from the front face ``fp`` [K] along p -> q through faces of the same orientation
    until a silhouette edge (boundary, or the neighbour faces the other way) is crossed; without
    ``neighbors`` the front face's exit edge. Screen positions of all vertices once; each step
    gathers only its faces' corners.

    Returns:
        ids [M] (the pairs, in their finishing order), their last face [M] and its crossed edge
        [M], and ok [M]: the crossing lies between the two centres and the edge is steep for
        horizontal pairs, flat for vertical ones (so every edge is counted once).
    """
    Vn = pos.shape[1]
    pd = pos.detach()
    scr = _screen(pd, H, W).reshape(-1, 2)  # [B * V, 2]
    w_ok = (pd[..., 3] > 0).reshape(-1)  # [B * V]
    nbr_flat = neighbors.reshape(-1) if neighbors is not None else None
    s, s_ok = _screen_corners(scr, w_ok, tri, fp, view, Vn)
    ref_sign = torch.sign(_cross(s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]))
    steps = _MAX_WALK if neighbors is not None else 1
    act = torch.arange(len(fp), device=fp.device)  # pairs still walking
    face, a_view, a_pxy, a_dvec, a_ref = fp, view, pxy, dvec, ref_sign
    done_ids, done_face, done_k, done_t, done_ev = [], [], [], [], []
    for step in range(steps):
        t_min, k, good, ev = _leave_face(s, s_ok, a_pxy, a_dvec)
        if neighbors is None or step == steps - 1:
            stop = torch.ones_like(good)
        else:
            nb = nbr_flat.index_select(0, face * 3 + k)
            sn, sn_ok = _screen_corners(scr, w_ok, tri, nb.clamp(min=0), a_view, Vn)
            an = _cross(sn[:, 1] - sn[:, 0], sn[:, 2] - sn[:, 0])
            stop = (nb < 0) | (torch.sign(an) != a_ref) | ~sn_ok | (t_min > 1) | ~good
        si = stop.nonzero()[:, 0]
        done_ids.append(act.index_select(0, si))
        done_face.append(face.index_select(0, si))
        done_k.append(k.index_select(0, si))
        t_s = t_min.index_select(0, si)
        done_t.append(torch.where(good.index_select(0, si), t_s, torch.full_like(t_s, float("inf"))))
        done_ev.append(ev.index_select(0, si).gather(1, done_k[-1][:, None, None].expand(-1, 1, 2))[:, 0])
        if len(si) == len(stop):
            break
        gi = (~stop).nonzero()[:, 0]
        act, face = act.index_select(0, gi), nb.index_select(0, gi)
        s, s_ok = sn.index_select(0, gi), sn_ok.index_select(0, gi)
        a_view, a_pxy, a_dvec, a_ref = (t.index_select(0, gi) for t in (a_view, a_pxy, a_dvec, a_ref))
    ids = torch.cat(done_ids)
    fin_face, fin_k, fin_t, ev_fin = torch.cat(done_face), torch.cat(done_k), torch.cat(done_t), torch.cat(done_ev)
    ok = torch.isfinite(fin_t) & (fin_t >= 0) & (fin_t <= 1)
    steep = ev_fin[:, 1].abs() >= ev_fin[:, 0].abs()
    ok &= torch.where(horiz.index_select(0, ids), steep, ~steep)
    return ids, fin_face, fin_k, ok


def _crossing(
    pos: Tensor, tri: Tensor, faces: Tensor, ks: Tensor, view: Tensor, pxy: Tensor, dvec: Tensor, H: int, W: int
) -> Tensor:
    """[M] where the ray p -> q crosses edge ``ks`` [M] of ``faces`` [M] (0 at p, 1 at q), with
    gradients to that edge's clip-space vertices in ``pos`` [B, V, 4]."""
    i = _corner_rows(tri, faces, view, pos.shape[1])
    corners = pos.reshape(-1, 4).index_select(0, i).reshape(-1, 3, 4)  # [M, 3, 4] clip vertices in their view
    e, de, _, _ = _exit_edge(_screen(corners, H, W), pxy, dvec)
    return -(e.gather(1, ks[:, None]) / de.gather(1, ks[:, None]))[:, 0]


def _blend(color: Tensor, ps: Tensor, qs: Tensor, t_star: Tensor) -> Tensor:
    """``color`` [B, H, W, C] with each pair's colours blended by how far past the midpoint the edge lies.

    The edge inside q's pixel (``t_star`` [M] > 0.5): q gains coverage alpha of p's colour;
    else p loses -alpha of its own to q's. ``ps``, ``qs``: [M] flat pixel indices.
    """
    B, H, W, C = color.shape
    flat = color.reshape(-1, C)
    cp, cq = flat.index_select(0, ps), flat.index_select(0, qs)
    alpha = (t_star - 0.5).to(color.dtype)[:, None]
    into_q = alpha > 0
    target = torch.where(into_q[:, 0], qs, ps)
    delta = torch.where(into_q, alpha * (cp - cq), (-alpha) * (cq - cp))
    out = flat.index_add(0, target, delta)
    return out.reshape(B, H, W, C)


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
    B, H, W = color.shape[:3]
    assert (B, H, W) == tuple(frags.tri_id.shape), (color.shape, frags.tri_id.shape)
    T = frags.tri_id.reshape(-1)
    depth = frags.depth.detach().reshape(-1) if neighbors is not None else None
    pa, pb, horiz = _edge_pairs(frags.tri_id, color.detach(), neighbors is None)
    if len(pa) == 0:
        return color
    p, q, view, pxy, dvec = _front_pixels(T, depth, pa, pb, horiz, H, W, pos.dtype)
    with torch.no_grad():
        ids, fin_face, fin_k, ok = _walk_to_silhouette(pos, tri, neighbors, T.index_select(0, p), view, pxy, dvec,
                                                       horiz, H, W)
    keep = ok.nonzero()[:, 0]
    if len(keep) == 0:
        return color
    sel = ids.index_select(0, keep)  # the pairs, in their finishing order (the sums below do not care)
    # the crossing point, now with gradients to the crossing edge's vertices
    t_star = _crossing(pos, tri, fin_face.index_select(0, keep), fin_k.index_select(0, keep), view.index_select(0, sel),
                       pxy.index_select(0, sel), dvec.index_select(0, sel), H, W)
    return _blend(color, p.index_select(0, sel), q.index_select(0, sel), t_star)
