"""Smooth selection: one consistent trajectory from the per-view candidates of the search.

The object undergoes little or no acceleration (LEO Sec. 3.2). Pairs of candidates of nearby
views propose constant angular velocities (RANSAC, :func:`fit_constant_rate`); the proposals
that the most views agree with become trajectory hypotheses, which picks one branch among a
symmetric model's twins. A second-order Viterbi pass (:func:`select_sequence`: no constant rate
needed) with :func:`repair_outliers` gives one more. :func:`trajectory_hypotheses` returns them
all as :class:`Hypothesis` objects for the refinement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from studio.poses.config import PoseFitConfig, SmoothConfig
from studio.poses.rotations import geodesic_deg, so3_exp, so3_exp_np, so3_log, so3_log_np
from studio.poses.search import Candidates
from studio.poses.silhouettes import SilhouetteRenderer, mask_stats, place_model, resize_masks

__all__ = [
    "ConstantRate",
    "Hypothesis",
    "fit_constant_rate",
    "repair_outliers",
    "select_sequence",
    "trajectory_hypotheses",
]


def select_sequence(cands: Candidates, cfg: SmoothConfig) -> np.ndarray:
    """[N] candidate index per view minimizing Dice + rotation acceleration (second-order Viterbi).

    Cost of a choice: ``sum_i dice_i / sigma_dice + sum_i min(|w_i - w_{i-1}| / sigma_acc, cap)
    + sum_i |w_i| / sigma_vel`` with ``w_i = log(R_{i+1} R_i^T)`` the frame-to-frame rotation
    (camera frame, degrees). The state is the pair (candidate at i-1, candidate at i), so the
    constant-velocity term is exact; C^3 work per view.
    """
    L = cands.loss
    N, C = L.shape
    finite = np.isfinite(L)
    unary = np.where(finite, L / cfg.sigma_dice, 1e9)
    if N == 1:
        return np.array([int(np.argmin(unary[0]))])
    # rel[i, a, b]: rotation from candidate a at view i to candidate b at view i + 1
    rel = so3_log_np(np.einsum("nbij,nakj->nabik", cands.R[1:], cands.R[:-1]))  # [N-1, C, C, 3]
    rel_deg = np.degrees(rel)
    speed = np.linalg.norm(rel_deg, axis=-1) / cfg.sigma_velocity_deg  # [N-1, C, C]
    D = unary[0][:, None] + unary[1][None, :] + speed[0]  # D[a, b]: a at 0, b at 1
    back = []
    for i in range(1, N - 1):
        acc = np.linalg.norm(rel_deg[i][None, :, :] - rel_deg[i - 1][:, :, None], axis=-1)  # [a, b, c]
        cost = D[:, :, None] + np.minimum(acc / cfg.sigma_acceleration_deg, cfg.acceleration_cap)
        cost = cost + speed[i][None] + unary[i + 1][None, None, :]
        back.append(np.argmin(cost, 0))  # [b, c] -> a
        D = np.min(cost, 0)
    b, c = np.unravel_index(int(np.argmin(D)), D.shape)
    idx = [c, b]
    for bk in reversed(back):
        a = bk[idx[-1], idx[-2]]
        idx.append(a)
    return np.array(idx[::-1], dtype=np.int64)


@dataclass
class ConstantRate:
    """A constant angular velocity trajectory ``R_j = exp((j - i) w) R_i`` (camera-frame rate).

    Attributes:
        w: [3] rotation per frame (rad, camera frame). R_ref: [3, 3] rotation at view ``ref``.
        assignment: [N] the candidate matched to each view's prediction, -1 where none is close.
        inliers: fraction of views with a matched candidate.
    """

    w: np.ndarray
    ref: int
    R_ref: np.ndarray
    assignment: np.ndarray
    inliers: float

    def predict(self, n: int) -> np.ndarray:
        """[n, 3, 3] the model's rotation at every view."""
        k = np.arange(n) - self.ref
        return so3_exp_np(k[:, None] * self.w[None]) @ self.R_ref


def fit_constant_rate(
    cands: Candidates, cfg: SmoothConfig, hypotheses: int = 1, gaps: Sequence[int] = (1, 2, 3)
) -> list[ConstantRate]:
    """RANSAC-style fits of a constant-rate rotation to the candidates of every view.

    Every pair of candidates of views ``i`` and ``i + k`` (k in ``gaps``) proposes a rate
    ``w = log(R_{i+k} R_i^T) / k``. A proposal costs, per view, ``min(a / outlier_deg, cap) +
    dice / sigma_dice`` for its best candidate (``a``: angle between candidate and prediction);
    the cheapest proposals are polished by least squares on their inliers (``a < outlier_deg``).
    One consistent branch comes out even when a symmetric model's candidates mix several (a
    box's 180-degree twins), and views whose search failed get the prediction.

    Args:
        hypotheses: how many distinct trajectories to return, best first. Several are worth
            refining: the depth-reversed twin of a nearly mirror-symmetric object is as smooth
            and, at the search resolution, nearly as good as the truth.

    Returns:
        Up to ``hypotheses`` fits whose predicted trajectories differ by more than
        ``outlier_deg`` on average.
    """
    R, L = cands.R, cands.loss
    N, C = L.shape
    unary = np.where(np.isfinite(L), L / cfg.sigma_dice, 1e6)
    W, I, R0 = [], [], []
    for k in gaps:
        if k >= N:
            continue
        rel = so3_log_np(np.einsum("nbij,nakj->nabik", R[k:], R[:-k]))  # [N-k, C, C, 3]
        ok = np.isfinite(L[:-k])[:, :, None] & np.isfinite(L[k:])[:, None, :]
        ok &= np.linalg.norm(rel, axis=-1) / k <= math.radians(cfg.max_rate_deg)
        ii, aa, bb = np.nonzero(ok)
        W.append(rel[ii, aa, bb] / k)
        I.append(ii)
        R0.append(R[ii, aa])
    if not W:  # one view
        return [ConstantRate(np.zeros(3), 0, R[0, 0], np.zeros(N, dtype=np.int64), 1.0)]
    W, I, R0 = np.concatenate(W), np.concatenate(I), np.concatenate(R0)
    if not len(W):
        return []
    sig = cfg.outlier_deg
    costs = []
    for h0 in range(0, len(W), 512):  # chunks of proposals bound the memory
        sl = slice(h0, h0 + 512)
        n = np.arange(N)[None, :] - I[sl, None]  # [H, N]
        P = so3_exp_np(n[..., None] * W[sl, None, :]) @ R0[sl, None]  # [H, N, 3, 3]
        ang = geodesic_deg(P[:, :, None], R[None])  # [H, N, C]
        costs.append((np.minimum(ang / sig, cfg.acceleration_cap) + unary[None]).min(-1).sum(-1))
    order = np.argsort(np.concatenate(costs))
    out: list[ConstantRate] = []
    for h in order[: 50 * hypotheses]:
        model = ConstantRate(W[h], int(I[h]), R0[h], np.zeros(N, dtype=np.int64), 0.0)
        P0 = model.predict(N)
        if any(geodesic_deg(P0, o.predict(N)).mean() < sig for o in out):
            continue
        for _ in range(2):  # polish on the inliers, then re-match
            ang = geodesic_deg(model.predict(N)[:, None], R)  # [N, C]
            score = np.where(ang < sig, ang / sig + unary, np.inf)
            assign = np.where(np.isfinite(score).any(1), np.argmin(score, 1), -1)
            good = np.nonzero(assign >= 0)[0]
            if len(good) >= 2:
                model = _polish_rate(model, R[good, assign[good]], good)
            model.assignment, model.inliers = assign, float(len(good) / N)
        if any(geodesic_deg(model.predict(N), o.predict(N)).mean() < sig for o in out):
            continue
        out.append(model)
        if len(out) == hypotheses:
            break
    return out


def _polish_rate(model: ConstantRate, Rg: np.ndarray, views: np.ndarray) -> ConstantRate:
    """Least squares on ``sum_j |log(R_j (exp((j - ref) w) R_ref)^T)|^2`` over matched views."""
    w = torch.tensor(model.w, dtype=torch.float64, requires_grad=True)
    d = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    Rr = torch.tensor(model.R_ref, dtype=torch.float64)
    Rt = torch.tensor(Rg, dtype=torch.float64)
    k = torch.tensor(views - model.ref, dtype=torch.float64)
    opt = torch.optim.LBFGS([w, d], max_iter=50, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        P = so3_exp(k[:, None] * w[None]) @ (so3_exp(d) @ Rr)
        loss = so3_log(Rt @ P.transpose(1, 2)).square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        R_ref = (so3_exp(d) @ Rr).numpy()
    return ConstantRate(w.detach().numpy(), model.ref, R_ref, model.assignment, model.inliers)


def _slerp_mid(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w = Rotation.from_matrix(R2 @ R1.T).as_rotvec()
    return Rotation.from_rotvec(0.5 * w).as_matrix() @ R1


def _predictions(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each view's pose predicted from its neighbours at constant velocity ([N, 3, 3], [N, 3])."""
    from scipy.spatial.transform import Rotation

    N = len(R)
    Rp, tp = R.copy(), t.copy()
    for i in range(1, N - 1):
        Rp[i], tp[i] = _slerp_mid(R[i - 1], R[i + 1]), 0.5 * (t[i - 1] + t[i + 1])
    if N >= 3:
        w = Rotation.from_matrix(R[2] @ R[1].T).as_rotvec()
        Rp[0], tp[0] = Rotation.from_rotvec(-w).as_matrix() @ R[1], 2 * t[1] - t[2]
        w = Rotation.from_matrix(R[-2] @ R[-3].T).as_rotvec()
        Rp[-1], tp[-1] = Rotation.from_rotvec(w).as_matrix() @ R[-2], 2 * t[-2] - t[-3]
    return Rp, tp


def repair_outliers(R: np.ndarray, t: np.ndarray, threshold_deg: float, max_fraction: float = 0.34) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Replace views that break the constant-velocity pattern by their neighbours' interpolation.

    Greedy: the view furthest from its prediction (more than ``threshold_deg``) is replaced,
    the predictions are recomputed, and so on (at most ``max_fraction`` of the views).

    Returns:
        R [N, 3, 3], t [N, 3] and the replaced view indices.
    """
    R, t = R.copy(), t.copy()
    N = len(R)
    replaced: list[int] = []
    if N < 4:
        return R, t, replaced
    for _ in range(int(max_fraction * N)):
        Rp, tp = _predictions(R, t)
        err = geodesic_deg(R, Rp)
        i = int(np.argmax(err))
        if err[i] <= threshold_deg:
            break
        R[i], t[i] = Rp[i], tp[i]
        replaced.append(i)
    return R, t, replaced


# ================================================================= trajectory hypotheses
@dataclass(frozen=True, eq=False)
class Hypothesis:
    """One camera trajectory on its way through the refinement and the first round's tournament.

    Attributes:
        R, t: [N, 3, 3], [N, 3] cameras (normalized model frame).
        label: how it was chosen ("constant-rate 1", "viterbi", "best candidate", "given cameras").
        replaced: views whose pose came from the trajectory fit or the neighbours' interpolation.
        dice: [N] loss per view after its latest refinement (None before the first).
        vertices: [V, 3] the model as refined with these cameras (None: the shared model).
        mirrored: the depth-reversed twin (mirrored model, ``M R M`` cameras).
    """

    R: Tensor
    t: Tensor
    label: str
    replaced: list[int]
    dice: Tensor | None = None
    vertices: Tensor | None = None
    mirrored: bool = False


def trajectory_hypotheses(
    renderer: SilhouetteRenderer, masks: Tensor, K: Tensor, cands: Candidates, cfg: PoseFitConfig, log
) -> list[Hypothesis]:
    """Trajectory hypotheses from the candidates: constant-rate fits and a Viterbi selection.

    Returns:
        One :class:`Hypothesis` per trajectory (no loss yet), the constant-rate fits first.
    """
    N = cands.loss.shape[0]
    rows = np.arange(N)
    as_t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    if not cfg.smooth.enabled or N < 3:
        idx = np.argmin(cands.loss, 1) if not cfg.smooth.enabled or N < 2 else select_sequence(cands, cfg.smooth)
        return [Hypothesis(as_t(cands.R[rows, idx]), as_t(cands.t[rows, idx]), "best candidate", [])]
    out: list[Hypothesis] = []
    for k, rate in enumerate(fit_constant_rate(cands, cfg.smooth, cfg.smooth.hypotheses)):
        if rate.inliers < cfg.smooth.min_inliers:
            continue
        a = rate.assignment
        R = rate.predict(N)
        t = np.zeros((N, 3))
        hit = a >= 0
        R[hit], t[hit] = cands.R[rows[hit], a[hit]], cands.t[rows[hit], a[hit]]
        miss = np.nonzero(~hit)[0].tolist()
        R, t = as_t(R), as_t(t)
        if miss:
            m, Kc, size = resize_masks(masks[miss], K[miss], cfg.search.resolution)
            xy, area = mask_stats(m, Kc)
            t[miss] = place_model(renderer, R[miss], Kc, xy, area, size).float()
        log(f"constant-rate fit {k + 1}: {math.degrees(float(np.linalg.norm(rate.w))):.2f} deg per frame, "
            f"{100 * rate.inliers:.0f} % of the views match a candidate" + (f"; predicted views {miss}" if miss else ""))
        out.append(Hypothesis(R, t, f"constant-rate {k + 1}", miss))
    # the Viterbi selection is always a hypothesis too: it needs no constant rate
    idx = select_sequence(cands, cfg.smooth)
    R, t, replaced = repair_outliers(cands.R[rows, idx], cands.t[rows, idx], cfg.smooth.outlier_deg)
    log("second-order Viterbi selection" + (f", replaced outlier views {replaced} by interpolation" if replaced else ""))
    out.append(Hypothesis(as_t(R), as_t(t), "viterbi", replaced))
    return out
