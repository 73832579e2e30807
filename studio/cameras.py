"""Pinhole cameras in the OpenCV convention, batched.

Convention (the same as NDS, IDR/NeuS and COLMAP): a world point X maps to the pixel
``x ~ K (R X + t)``; the camera looks along +z, +x is right and +y is down in the image;
pixel (0, 0) is the *centre* of the top-left pixel. ``R`` is ``R_camera_world`` and the
camera centre in world coordinates is ``-R^T t``.

The rasterizer (``studio.render``) consumes clip-space positions produced by
:meth:`Cameras.project_clip`. Our clip space differs from OpenGL in one respect: clip ``y``
points *down*, so that NDC ``y = -1`` is the top edge of image row 0. NDC and pixels relate by
``u = (x_ndc + 1) W / 2 - 0.5`` (so pixel centres are integers, as in OpenCV).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)


def _as_tensor(x, like: Tensor | None = None, dtype=torch.float32) -> Tensor:
    if isinstance(x, Tensor):
        return x if like is None else x.to(device=like.device, dtype=like.dtype)
    t = torch.as_tensor(np.asarray(x), dtype=dtype)
    return t if like is None else t.to(device=like.device, dtype=like.dtype)


@dataclasses.dataclass
class Cameras:
    """A batch of N pinhole cameras that share one image size.

    Attributes:
        K: [N, 3, 3] intrinsics (pixels; K[2, 2] == 1).
        R: [N, 3, 3] rotation ``R_camera_world``.
        t: [N, 3] translation, ``X_camera = R X_world + t``.
        width: image width in pixels.
        height: image height in pixels.
    """

    K: Tensor
    R: Tensor
    t: Tensor
    width: int
    height: int

    def __post_init__(self) -> None:
        self.K = _as_tensor(self.K)
        self.R = _as_tensor(self.R, like=self.K)
        self.t = _as_tensor(self.t, like=self.K)
        if self.K.dim() == 2:
            self.K, self.R, self.t = self.K[None], self.R[None], self.t[None]
        if self.t.dim() == 3:  # [N, 3, 1] -> [N, 3]
            self.t = self.t[..., 0]
        n = self.K.shape[0]
        assert self.K.shape == (n, 3, 3), self.K.shape
        assert self.R.shape == (n, 3, 3), self.R.shape
        assert self.t.shape == (n, 3), self.t.shape
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return self.K.shape[0]

    def __getitem__(self, idx) -> "Cameras":
        if isinstance(idx, int):
            idx = slice(idx, idx + 1) if idx != -1 else slice(-1, None)
        elif isinstance(idx, (list, tuple, np.ndarray)):
            idx = torch.as_tensor(np.asarray(idx), dtype=torch.long, device=self.K.device)
        return Cameras(self.K[idx], self.R[idx], self.t[idx], self.width, self.height)

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    def to(self, device=None, dtype=None) -> "Cameras":
        f = lambda x: x.to(device=device, dtype=dtype or x.dtype)  # noqa: E731
        return Cameras(f(self.K), f(self.R), f(self.t), self.width, self.height)

    @staticmethod
    def cat(cams: Sequence["Cameras"]) -> "Cameras":
        w, h = cams[0].width, cams[0].height
        if any(c.width != w or c.height != h for c in cams):
            raise ValueError("cannot concatenate cameras with different image sizes")
        return Cameras(
            torch.cat([c.K for c in cams]), torch.cat([c.R for c in cams]), torch.cat([c.t for c in cams]), w, h
        )

    # ---------------------------------------------------------------- geometry
    @property
    def centers(self) -> Tensor:
        """[N, 3] camera centres in world coordinates, ``-R^T t``."""
        return -(self.R.transpose(1, 2) @ self.t[..., None])[..., 0]

    def world_to_camera(self, points: Tensor) -> Tensor:
        """points [P, 3] or [N, P, 3] -> [N, P, 3] in camera coordinates."""
        if points.dim() == 2:
            return torch.einsum("nij,pj->npi", self.R, points) + self.t[:, None]
        return torch.einsum("nij,npj->npi", self.R, points) + self.t[:, None]

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Project world points to pixels.

        Args:
            points: [P, 3] or [N, P, 3] world points.

        Returns:
            uv: [N, P, 2] pixel coordinates (OpenCV: (0, 0) = centre of the top-left pixel).
            depth: [N, P] camera-space z (positive in front of the camera).
        """
        xc = self.world_to_camera(points)
        z = xc[..., 2]
        proj = torch.einsum("nij,npj->npi", self.K, xc)
        uv = proj[..., :2] / z[..., None]
        return uv, z

    def near_far(self, bbox: Tensor, margin: float = 0.1) -> tuple[Tensor, Tensor]:
        """[N] near and far planes that enclose an axis-aligned box.

        Args:
            bbox: [2, 3] (min corner, max corner) in world coordinates.
            margin: relative slack added on both sides.
        """
        bbox = _as_tensor(bbox, like=self.K)
        idx = torch.tensor(
            [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=bbox.device
        )
        corners = torch.stack([bbox[idx[:, 0], 0], bbox[idx[:, 1], 1], bbox[idx[:, 2], 2]], -1)
        z = self.world_to_camera(corners)[..., 2]  # [N, 8]
        diag = (bbox[1] - bbox[0]).norm()
        far = z.max(1).values * (1 + margin) + 1e-3 * diag
        near = (z.min(1).values * (1 - margin)).clamp(min=float(1e-3 * diag))
        return near, far

    def projection_matrix(self, near: Tensor | float, far: Tensor | float) -> Tensor:
        """[N, 4, 4] ``P`` with ``clip = P @ [X_camera, 1]`` (see the module docstring)."""
        n_cam = len(self)
        near = torch.as_tensor(near, dtype=self.dtype, device=self.device).expand(n_cam)
        far = torch.as_tensor(far, dtype=self.dtype, device=self.device).expand(n_cam)
        W, H = self.width, self.height
        K = self.K
        P = torch.zeros(n_cam, 4, 4, dtype=self.dtype, device=self.device)
        P[:, 0, 0] = 2 * K[:, 0, 0] / W
        P[:, 0, 1] = 2 * K[:, 0, 1] / W
        P[:, 0, 2] = 2 * (K[:, 0, 2] + 0.5) / W - 1
        P[:, 1, 1] = 2 * K[:, 1, 1] / H
        P[:, 1, 2] = 2 * (K[:, 1, 2] + 0.5) / H - 1
        P[:, 2, 2] = (far + near) / (far - near)
        P[:, 2, 3] = -2 * far * near / (far - near)
        P[:, 3, 2] = 1
        return P

    def full_matrix(self, near: Tensor | float, far: Tensor | float) -> Tensor:
        """[N, 4, 4] world -> clip."""
        Rt = torch.zeros(len(self), 4, 4, dtype=self.dtype, device=self.device)
        Rt[:, :3, :3] = self.R
        Rt[:, :3, 3] = self.t
        Rt[:, 3, 3] = 1
        return self.projection_matrix(near, far) @ Rt

    def project_clip(self, vertices: Tensor, near: Tensor | float, far: Tensor | float) -> Tensor:
        """World vertices [V, 3] (or [N, V, 3]) -> clip-space positions [N, V, 4] for ``rasterize``.

        Differentiable with respect to the vertices. The cameras are cast to the vertices' dtype.
        """
        M = self.full_matrix(near, far).to(vertices.dtype)
        vh = torch.cat([vertices, torch.ones_like(vertices[..., :1])], -1)
        if vertices.dim() == 2:
            return torch.einsum("nij,vj->nvi", M, vh)
        return torch.einsum("nij,nvj->nvi", M, vh)

    def rays(self, view: Tensor, uv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The rays through pixel positions, one camera per ray: the one ray generator of the
        project (:meth:`pixel_rays`, ``studio.nerf.render.pixel_rays`` and the NeRF's training
        batches, renders and mesh extraction all call it, so their rays agree bit for bit).

        The ray of pixel (u, v) leaves the camera centre along ``R^T K^-1 [u, v, 1]``; integer
        coordinates are pixel centres (the module's convention; a dataset's ``pixel_offset``
        is already folded into ``K`` by ``load_dataset``), as the rasterizer's pixel centres are.

        Args:
            view: [R] long, the camera of each ray.
            uv: [R, 2] pixel coordinates, in the cameras' dtype.

        Returns:
            origins [R, 3] (camera centres, world), unit directions [R, 3] (world), and [R] the
            camera depth per unit of distance along the ray (``z = t * zscale``).
        """
        assert uv.dim() == 2 and uv.shape[1] == 2 and view.shape == uv.shape[:1], (view.shape, uv.shape)
        K_inv = torch.linalg.inv(self.K)[view]  # [R, 3, 3]
        pix = torch.cat([uv, torch.ones_like(uv[:, :1])], -1)
        d_cam = (K_inv @ pix[:, :, None])[:, :, 0]
        R = self.R[view]
        d = torch.nn.functional.normalize((R.transpose(1, 2) @ d_cam[:, :, None])[:, :, 0], dim=-1)
        zscale = (R[:, 2] * d).sum(-1)
        return self.centers[view], d, zscale

    def pixel_rays(self, uv: Tensor | None = None) -> Tensor:
        """Unit ray directions in world coordinates, from the camera centre through pixels
        (:meth:`rays`, batched by camera).

        Args:
            uv: [N, P, 2] pixel coordinates; all pixel centres of the image when None.

        Returns:
            [N, P, 3] (or [N, H, W, 3] when ``uv`` is None).
        """
        dense = uv is None
        if dense:
            v, u = torch.meshgrid(
                torch.arange(self.height, dtype=self.dtype, device=self.device),
                torch.arange(self.width, dtype=self.dtype, device=self.device),
                indexing="ij",
            )
            uv = torch.stack([u, v], -1).reshape(1, -1, 2).expand(len(self), -1, -1)
        n, p = uv.shape[:2]
        assert uv.shape == (len(self), p, 2), uv.shape
        view = torch.arange(n, device=self.device).repeat_interleave(p)
        d = self.rays(view, uv.reshape(n * p, 2))[1].reshape(n, p, 3)
        return d.reshape(n, self.height, self.width, 3) if dense else d

    # ---------------------------------------------------------------- resizing
    def scaled(self, width: int, height: int) -> "Cameras":
        """Intrinsics for the same cameras with the image resized to ``width`` x ``height``.

        Pixel centres follow the resize: ``u' = (u + 0.5) * width / W - 0.5``.
        """
        sx, sy = width / self.width, height / self.height
        S = torch.tensor([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], dtype=self.dtype, device=self.device)
        return Cameras(S @ self.K, self.R, self.t, width, height)

    # ------------------------------------------------------------- conversions
    @property
    def fov_y(self) -> Tensor:
        """[N] vertical field of view in radians."""
        return 2 * torch.atan(self.height / (2 * self.K[:, 1, 1]))

    def viser_poses(self) -> list[dict]:
        """Frustum poses for viser (OpenCV camera frame): wxyz of ``R_world_camera``, position,
        vertical fov (radians) and aspect (width / height), one dict per camera."""
        R_wc = self.R.transpose(1, 2).detach().cpu().double().numpy()
        pos = self.centers.detach().cpu().double().numpy()
        fov = self.fov_y.detach().cpu().double().numpy()
        return [
            dict(wxyz=rotmat_to_wxyz(R_wc[i]), position=pos[i], fov=float(fov[i]), aspect=self.width / self.height)
            for i in range(len(self))
        ]

    @staticmethod
    def from_opengl_c2w(c2w: Tensor | np.ndarray, K, width: int, height: int) -> "Cameras":
        """From OpenGL / Blender camera-to-world matrices [N, 4, 4] (x right, y up, looking down -z)."""
        c2w = _as_tensor(c2w)
        if c2w.dim() == 2:
            c2w = c2w[None]
        flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=c2w.dtype))
        R_wc = c2w[:, :3, :3] @ flip  # OpenCV camera axes in world coordinates
        R = R_wc.transpose(1, 2)
        t = -(R @ c2w[:, :3, 3:4])[..., 0]
        K = _as_tensor(K, like=R)
        if K.dim() == 2:
            K = K[None].expand(len(R), 3, 3).clone()
        return Cameras(K, R, t, width, height)

    def to_opengl_c2w(self) -> Tensor:
        """[N, 4, 4] OpenGL / Blender camera-to-world matrices."""
        flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=self.dtype, device=self.device))
        c2w = torch.zeros(len(self), 4, 4, dtype=self.dtype, device=self.device)
        c2w[:, :3, :3] = self.R.transpose(1, 2) @ flip
        c2w[:, :3, 3] = self.centers
        c2w[:, 3, 3] = 1
        return c2w

    @staticmethod
    def look_at(eye, target, up, K, width: int, height: int) -> "Cameras":
        """Cameras at ``eye`` [N, 3] looking at ``target`` [3] or [N, 3]; ``up`` [3] is image-up."""
        eye = _as_tensor(eye)
        if eye.dim() == 1:
            eye = eye[None]
        target = _as_tensor(target, like=eye).expand_as(eye)
        up = _as_tensor(up, like=eye).expand_as(eye)
        z = torch.nn.functional.normalize(target - eye, dim=-1)
        x = torch.nn.functional.normalize(torch.cross(z, up, dim=-1), dim=-1)  # y = z x x = -up
        y = torch.cross(z, x, dim=-1)
        R = torch.stack([x, y, z], 1)  # rows: camera axes in world coordinates
        t = -(R @ eye[..., None])[..., 0]
        K = _as_tensor(K, like=eye)
        if K.dim() == 2:
            K = K[None].expand(len(eye), 3, 3).clone()
        return Cameras(K, R, t, width, height)


def intrinsics_from_fov(fov_y_deg: float, width: int, height: int) -> Tensor:
    """[3, 3] K with square pixels and the principal point at the image centre."""
    f = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
    return torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float32)


def rotmat_to_wxyz(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z), numerically stable (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def wxyz_to_rotmat(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 projection ``P ~ K [R | t]`` into K (K[2,2] = 1, positive focal lengths), R, t.

    RQ decomposition of the left 3x3 block; signs fixed so that diag(K) > 0 and det(R) = +1.
    """
    P = np.asarray(P, dtype=np.float64)[:3, :4]
    M = P[:, :3]
    # RQ via QR of the flipped transpose.
    Pf = np.flipud(np.eye(3))
    Q, U = np.linalg.qr((Pf @ M).T)
    K = Pf @ U.T @ Pf
    R = Pf @ Q.T
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    scale = K[2, 2]
    t = np.linalg.solve(K, P[:, 3])
    if np.linalg.det(R) < 0:  # P was given up to a negative scale
        R, t = -R, -t
    return K / scale, R, t
