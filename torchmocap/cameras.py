"""A batched, device-agnostic rig of calibrated pinhole cameras with lens distortion.

Convention:
    - World frame: Z up, metres, floor at z = 0.
    - OpenCV cameras: ``x_cam = R @ x_world + t``; the camera looks down its +z axis, pixel
      ``(u, v)`` has u to the right and v down, integer pixel centres.
    - Distortion follows OpenCV's Brown–Conrady vector ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, ...]]])``
      as implemented by :func:`kornia.geometry.calibration.distort_points`.
    - ``sizes[c] = (width, height)`` in pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import torch
from kornia.geometry.calibration import distort_points, undistort_image, undistort_points
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

from .errors import CalibrationError, check_shape

_DIST_LENGTHS = (4, 5, 8, 12, 14)

#: A camera farther than this from the world origin is taken as a unit mistake (mm read as m).
MAX_CAMERA_DISTANCE_M = 100.0


def _pad_dist(dist: torch.Tensor) -> torch.Tensor:
    """Pad a (C, k) distortion tensor with zeros to the next length kornia accepts."""
    k = dist.shape[-1]
    if k in _DIST_LENGTHS:
        return dist
    n = next((n for n in _DIST_LENGTHS if n >= k), None)
    if n is None:
        raise CalibrationError(f"distortion vector has {k} coefficients; at most 14 are supported")
    return torch.nn.functional.pad(dist, (0, n - k))


def triangulate_rays(origins: torch.Tensor, dirs: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted least-squares intersection of one ray per camera for each of N points.

    Minimises ``sum_c w[c, n] * dist(X_n, ray_cn)^2`` in closed form (a 3x3 solve per point).

    Args:
        origins: (C, 3) ray origins (the camera centres).
        dirs: (C, N, 3) unit ray directions.
        weights: (C, N) non-negative weights (0: that camera does not see the point).

    Returns:
        (N, 3) points. A point with fewer than two non-parallel weighted rays is ill-posed: the
        tiny ridge term keeps the solve finite, but the result is meaningless; callers check the
        number of views.
    """
    eye = torch.eye(3, dtype=dirs.dtype, device=dirs.device)
    P = eye - dirs[..., :, None] * dirs[..., None, :]  # (C, N, 3, 3)
    A = (weights[..., None, None] * P).sum(0)
    b = (weights[..., None, None] * P @ origins[:, None, :, None]).sum(0)[..., 0]
    A = A + 1e-9 * eye
    return torch.linalg.solve(A, b)


@dataclass
class CameraRig:
    """C calibrated cameras held as batched tensors.

    Attributes:
        names: the C camera names, matching the capture's media names.
        K: intrinsics (C, 3, 3).
        R: world-to-camera rotations (C, 3, 3).
        t: world-to-camera translations (C, 3), metres.
        dist: OpenCV distortion coefficients (C, k), k in {4, 5, 8, 12, 14}.
        sizes: image sizes (C, 2) as (width, height) in pixels.
    """

    names: list[str]
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    dist: torch.Tensor
    sizes: torch.Tensor
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.names = [str(n) for n in self.names]
        C = len(self.names)
        dtype = self.K.dtype if torch.is_floating_point(self.K) else torch.get_default_dtype()
        dev = self.K.device
        self.K = torch.as_tensor(self.K, dtype=dtype, device=dev)
        self.R = torch.as_tensor(self.R, dtype=dtype, device=dev)
        self.t = torch.as_tensor(self.t, dtype=dtype, device=dev).reshape(C, 3)
        dist = torch.as_tensor(self.dist, dtype=dtype, device=dev)
        if dist.numel() == 0:
            dist = torch.zeros(C, 4, dtype=dtype, device=dev)
        self.dist = _pad_dist(dist.reshape(C, -1))
        self.sizes = torch.as_tensor(self.sizes, device=dev).reshape(C, 2).to(torch.long)
        check_shape(self.K, [str(C), "3", "3"], "K")
        check_shape(self.R, [str(C), "3", "3"], "R")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_rvec(
        cls,
        names: Sequence[str],
        K: torch.Tensor,
        rvec: torch.Tensor,
        t: torch.Tensor,
        dist: torch.Tensor | None = None,
        sizes: torch.Tensor | Sequence[Sequence[int]] | None = None,
    ) -> "CameraRig":
        """Build a rig from Rodrigues vectors ``rvec`` (C, 3) instead of rotation matrices."""
        rvec = torch.as_tensor(rvec, dtype=K.dtype, device=K.device)
        R = axis_angle_to_rotation_matrix(rvec.reshape(-1, 3))
        if dist is None:
            dist = torch.zeros(len(names), 4, dtype=K.dtype, device=K.device)
        if sizes is None:
            sizes = (2 * K[:, :2, 2]).round()
        return cls(list(names), K, R, t, dist, torch.as_tensor(sizes))

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return len(self.names)

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def rvec(self) -> torch.Tensor:
        """Rodrigues vectors of the rotations, (C, 3)."""
        return rotation_matrix_to_axis_angle(self.R)

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in the world, (C, 3): ``-R^T t``."""
        return -(self.R.transpose(-1, -2) @ self.t.unsqueeze(-1)).squeeze(-1)

    @property
    def widths(self) -> torch.Tensor:
        return self.sizes[:, 0]

    @property
    def heights(self) -> torch.Tensor:
        return self.sizes[:, 1]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "CameraRig":
        """A copy on ``device`` and/or with floating ``dtype``."""
        def mv(x: torch.Tensor) -> torch.Tensor:
            return x.to(device=device, dtype=dtype)

        return CameraRig(
            list(self.names), mv(self.K), mv(self.R), mv(self.t), mv(self.dist),
            self.sizes.to(device=device), dict(self.meta),
        )

    def index(self, name: str) -> int:
        """Index of the camera called ``name``; raises naming the known cameras."""
        try:
            return self.names.index(name)
        except ValueError:
            raise CalibrationError(f"no camera named {name!r}; the rig has {self.names}") from None

    def rotated(self, rotvec: torch.Tensor) -> "CameraRig":
        """A copy whose cameras are turned about their own centres.

        Camera ``c``'s new world-to-camera rotation is ``exp(rotvec[c]) @ R[c]`` (the turn is
        expressed in the camera's own frame) and its centre stays where it was; the
        intrinsics, distortion and sizes are unchanged. A small turn about the camera's y axis
        by ``a`` moves the image right by about ``f * a`` pixels, about its x axis by ``b`` up
        by about ``f * b``.

        Args:
            rotvec: (C, 3) axis-angle turns, radians.
        """
        check_shape(rotvec, [str(len(self)), "3"], "rotvec")
        dR = axis_angle_to_rotation_matrix(rotvec.to(self.R))
        R = dR @ self.R
        t = -(R @ self.centers.unsqueeze(-1)).squeeze(-1)
        return CameraRig(list(self.names), self.K, R, t, self.dist, self.sizes, dict(self.meta))

    def select(self, names: Iterable[str] | Iterable[int]) -> "CameraRig":
        """A rig holding only the given cameras (by name or index), in the order given."""
        idx = [n if isinstance(n, int) else self.index(n) for n in names]
        it = torch.tensor(idx, dtype=torch.long, device=self.device)
        return CameraRig(
            [self.names[i] for i in idx], self.K[it], self.R[it], self.t[it], self.dist[it],
            self.sizes[it], dict(self.meta),
        )

    def renamed(self, names: dict[str, str], source: str = "the calibration") -> "CameraRig":
        """A copy whose cameras ``old`` are called ``names[old]`` (the others keep their names).

        Raises:
            CalibrationError: a key names no camera of the rig, or two cameras would share a name.
        """
        from .errors import CalibrationError

        unknown = [k for k in names if k not in self.names]
        if unknown:
            raise CalibrationError(f"{source}: capture.camera_names renames {unknown}, but its cameras are {self.names}")
        new = [str(names.get(n, n)) for n in self.names]
        if len(set(new)) != len(new):
            raise CalibrationError(f"{source}: capture.camera_names {dict(names)} gives two cameras one name: {new}")
        return CameraRig(new, self.K, self.R, self.t, self.dist, self.sizes, dict(self.meta))

    def with_sizes(self, sizes: torch.Tensor | Sequence[Sequence[int]]) -> "CameraRig":
        """A copy whose intrinsics are scaled to new image sizes (C, 2) as (width, height).

        Pixel-centre convention: a pixel centre u maps to ``(u + 0.5) * s - 0.5``.
        """
        new = torch.as_tensor(sizes, device=self.device).reshape(len(self), 2).to(torch.long)
        s = new.to(self.dtype) / self.sizes.to(self.dtype)  # (C, 2)
        K = self.K.clone()
        K[:, 0, 0] *= s[:, 0]
        K[:, 0, 1] *= s[:, 0]
        K[:, 1, 1] *= s[:, 1]
        K[:, 0, 2] = (K[:, 0, 2] + 0.5) * s[:, 0] - 0.5
        K[:, 1, 2] = (K[:, 1, 2] + 0.5) * s[:, 1] - 0.5
        return CameraRig(list(self.names), K, self.R.clone(), self.t.clone(), self.dist.clone(), new, dict(self.meta))

    # ------------------------------------------------------------------ geometry
    def world_to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """Transform world points into every camera's frame.

        Args:
            points: world points (N, 3) or (B, N, 3).

        Returns:
            camera-frame points (C, N, 3) or (B, C, N, 3).
        """
        check_shape(points, ["*", "N", "3"], "points")
        x = points.unsqueeze(-3)  # (..., 1, N, 3)
        return x @ self.R.transpose(-1, -2) + self.t.unsqueeze(-2)

    def project(self, points: torch.Tensor, distort: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points to pixels in every camera, with lens distortion.

        Args:
            points: world points (N, 3) or (B, N, 3).
            distort: apply the lens distortion (as ``cv2.projectPoints``); else ideal pinhole.

        Returns:
            pixels (C, N, 2) or (B, C, N, 2), and depths (C, N) or (B, C, N) along each camera's
            optical axis. Points behind a camera (depth <= 0) get meaningless pixels; use
            :meth:`in_view` to mask them.
        """
        xc = self.world_to_camera(points)
        z = xc[..., 2]
        zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
        xy = xc[..., :2] / zs.unsqueeze(-1)
        K = self.K
        uv = xy @ K[:, :2, :2].transpose(-1, -2) + K[:, :2, 2].unsqueeze(-2)
        if distort and bool((self.dist != 0).any()):
            # kornia broadcasts the leading dims: uv (..., C, N, 2), K (C,3,3), dist (C,k)
            uv = distort_points(uv, K, self.dist)
        return uv, z

    def in_view(self, pixels: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
        """Whether projected points fall inside each image and in front of the camera.

        Args:
            pixels: (…, C, N, 2) from :meth:`project`.
            depths: (…, C, N) from :meth:`project`.

        Returns:
            a bool mask (…, C, N).
        """
        w = self.sizes[:, 0].to(pixels.dtype).unsqueeze(-1)
        h = self.sizes[:, 1].to(pixels.dtype).unsqueeze(-1)
        u, v = pixels[..., 0], pixels[..., 1]
        return (depths > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)

    def undistort_points(self, pixels: torch.Tensor, num_iters: int = 10) -> torch.Tensor:
        """Remove lens distortion from measured pixels.

        Args:
            pixels: distorted pixels (C, N, 2) or (B, C, N, 2).
            num_iters: fixed-point iterations of kornia's undistortion.

        Returns:
            ideal pinhole pixels, same shape.
        """
        check_shape(pixels, ["*", str(len(self)), "N", "2"], "pixels")
        if not bool((self.dist != 0).any()):
            return pixels
        return undistort_points(pixels, self.K, self.dist, num_iters=num_iters)

    def pixel_to_ray(self, pixels: torch.Tensor, undistort: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Back-project pixels to world rays.

        Args:
            pixels: (C, N, 2) or (B, C, N, 2) pixels in each camera.
            undistort: remove lens distortion first.

        Returns:
            origins (C, 3) (the camera centres) and unit world directions, same leading shape as
            ``pixels`` with a trailing 3.
        """
        px = self.undistort_points(pixels) if undistort else pixels
        Kinv = torch.linalg.inv(self.K)  # (C, 3, 3)
        ones = torch.ones_like(px[..., :1])
        d_cam = torch.cat([px, ones], -1) @ Kinv.transpose(-1, -2)
        d_world = d_cam @ self.R  # R^T d, row-vector form
        return self.centers, torch.nn.functional.normalize(d_world, dim=-1)

    def undistort_images(self, images: torch.Tensor) -> torch.Tensor:
        """Undistort one image per camera.

        Args:
            images: (C, ch, H, W) or (B, C, ch, H, W) floating images, camera-major.

        Returns:
            undistorted images of the same shape (pinhole with the same K).
        """
        if not bool((self.dist != 0).any()):
            return images
        if images.dim() == 5:
            B = images.shape[0]
            out = [self.undistort_images(images[b]) for b in range(B)]
            return torch.stack(out)
        check_shape(images, [str(len(self)), "ch", "H", "W"], "images")
        return undistort_image(images, self.K.to(images.dtype), self.dist.to(images.dtype))

    # ------------------------------------------------------------------ validation
    def validate(self, source: str = "calibration", aim_point: torch.Tensor | None = None) -> list[str]:
        """Check the rig and raise on invalid cameras; return non-fatal warnings.

        Raises :class:`CalibrationError` naming ``source`` and the camera for: duplicate names,
        non-orthonormal rotations or det = -1, non-positive focal lengths, a principal point far
        outside the image, and a camera farther than :data:`MAX_CAMERA_DISTANCE_M` from the origin
        (a unit mistake, e.g. millimetres read as metres).
        """
        warnings: list[str] = []
        seen: set[str] = set()
        for n in self.names:
            if n in seen:
                raise CalibrationError(f"{source}: duplicate camera name {n!r}")
            seen.add(n)
        R = self.R.double()
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        ortho_err = (R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2))
        det = torch.linalg.det(R)
        centers = self.centers.double()
        for c, name in enumerate(self.names):
            where = f"{source}: camera {name!r}"
            if not torch.isfinite(self.K[c]).all() or not torch.isfinite(self.R[c]).all() or not torch.isfinite(self.t[c]).all():
                raise CalibrationError(f"{where}: non-finite calibration values")
            if ortho_err[c] > 1e-3:
                raise CalibrationError(
                    f"{where}: rotation is not orthonormal (max |R R^T - I| = {ortho_err[c]:.3g}, det={det[c]:.3f})"
                )
            if det[c] < 0:
                raise CalibrationError(f"{where}: rotation has det = {det[c]:.3f} (a reflection, not a rotation)")
            fx, fy = float(self.K[c, 0, 0]), float(self.K[c, 1, 1])
            if fx <= 0 or fy <= 0:
                raise CalibrationError(f"{where}: focal length must be positive (fx={fx:g}, fy={fy:g})")
            w, h = int(self.sizes[c, 0]), int(self.sizes[c, 1])
            if w <= 0 or h <= 0:
                raise CalibrationError(f"{where}: image size must be positive (got {w}x{h})")
            cx, cy = float(self.K[c, 0, 2]), float(self.K[c, 1, 2])
            if not (-0.5 * w <= cx <= 1.5 * w and -0.5 * h <= cy <= 1.5 * h):
                raise CalibrationError(
                    f"{where}: principal point ({cx:.1f}, {cy:.1f}) is far outside the {w}x{h} image"
                )
            dist_m = float(centers[c].norm())
            if dist_m > MAX_CAMERA_DISTANCE_M:
                raise CalibrationError(
                    f"{where}: camera centre is {dist_m:.0f} m from the world origin; "
                    "this looks like millimetres read as metres"
                )
            if abs(fx - fy) > 0.2 * max(fx, fy):
                warnings.append(f"{where}: fx={fx:.1f} and fy={fy:.1f} differ by more than 20%")
        return warnings

    def summary_rows(self) -> list[dict]:
        """One plain-Python row per camera: size, focal, principal point and centre."""
        rows = []
        centers = self.centers
        for c, n in enumerate(self.names):
            rows.append({
                "camera": n,
                "width": int(self.sizes[c, 0]),
                "height": int(self.sizes[c, 1]),
                "fx": float(self.K[c, 0, 0]),
                "fy": float(self.K[c, 1, 1]),
                "cx": float(self.K[c, 0, 2]),
                "cy": float(self.K[c, 1, 2]),
                "center": [float(v) for v in centers[c]],
            })
        return rows


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera (R, t) of OpenCV cameras at ``eye`` looking at ``target``.

    Args:
        eye: camera centres (C, 3).
        target: points looked at (C, 3) or (3,).
        up: world up (3,), default +Z.

    Returns:
        R (C, 3, 3) and t (C, 3), with image v pointing down (towards -up).
    """
    if up is None:
        up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype, device=eye.device)
    z = torch.nn.functional.normalize(target - eye, dim=-1)
    x = torch.nn.functional.normalize(torch.cross(z, up.expand_as(z), dim=-1), dim=-1)
    y = torch.cross(z, x, dim=-1)
    R = torch.stack([x, y, z], dim=-2)
    t = -(R @ eye.unsqueeze(-1)).squeeze(-1)
    return R, t


def ring_rig(
    num_cameras: int = 8,
    radius: float = 4.0,
    height: float = 1.5,
    target_height: float = 1.0,
    size: tuple[int, int] = (640, 480),
    fov_deg: float = 50.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    names: Sequence[str] | None = None,
) -> CameraRig:
    """A ring of cameras around the origin looking at a point above it.

    Args:
        num_cameras: C.
        radius: horizontal distance of each camera from the Z axis, metres.
        height: camera height above the floor, metres.
        target_height: height of the point every camera looks at, metres.
        size: (width, height) in pixels, default VGA.
        fov_deg: horizontal field of view in degrees.

    Returns:
        a :class:`CameraRig` with no distortion.
    """
    C = num_cameras
    ang = torch.arange(C, dtype=dtype, device=device) * (2 * torch.pi / C)
    eye = torch.stack([radius * torch.cos(ang), radius * torch.sin(ang), torch.full_like(ang, height)], -1)
    target = torch.tensor([0.0, 0.0, target_height], dtype=dtype, device=device).expand(C, 3)
    R, t = look_at(eye, target)
    w, h = size
    f = 0.5 * w / torch.tan(torch.deg2rad(torch.tensor(fov_deg / 2, dtype=dtype)))
    K = torch.zeros(C, 3, 3, dtype=dtype, device=device)
    K[:, 0, 0] = f
    K[:, 1, 1] = f
    K[:, 0, 2] = (w - 1) / 2
    K[:, 1, 2] = (h - 1) / 2
    K[:, 2, 2] = 1
    names = list(names) if names is not None else [f"cam{c + 1:02d}" for c in range(C)]
    return CameraRig(names, K, R, t, torch.zeros(C, 5, dtype=dtype, device=device),
                     torch.tensor([[w, h]] * C, device=device))
