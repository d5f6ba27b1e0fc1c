"""A small, exact, batched-over-cameras mesh rasteriser.

The rasteriser draws a triangle mesh into every camera of a :class:`~torchmocap.cameras.CameraRig`
with a torch z-buffer (no OpenGL, CPU or GPU alike). It gives:

- exact silhouettes (C, H, W): a pixel is inside when its centre lies inside a projected
  triangle (union over all triangles, front- and back-facing);
- per-pixel face index, depth and perspective-correct barycentric coordinates;
- per-vertex normals and Lambertian (Gouraud) shading of per-vertex colours from one
  directional light, and the per-segment body colours.

The pipeline uses it for the silhouette IoU and the overlays
(:func:`camera_silhouette`); the synthetic scene (background plates, floor shadow, shaded
colour frames) built on it is :mod:`torchmocap.synthetic.scene`.

Convention:
    - World frame Z up, metres, floor z = 0; OpenCV cameras (``x_cam = R x_world + t``), integer
      pixel centres, ``(u, v)`` = (right, down); images are (H, W) or (H, W, 3) RGB uint8.
    - Lens distortion is applied to the vertices only (each triangle is then drawn with
      straight edges between its distorted corners). This is exact at the vertices and accurate
      to well below a pixel for small triangles (a body mesh has triangles of a few pixels);
      very large triangles under strong distortion are drawn with straight instead of curved
      edges.
    - Triangles with any corner at depth <= ``near`` are skipped (no near-plane clipping).
    - Every camera of one call must have the same image size (the outputs are stacked).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .cameras import CameraRig
from .errors import ShapeError, check_shape

__all__ = [
    "Raster",
    "rasterize",
    "render_masks",
    "camera_silhouette",
    "silhouette_iou",
    "vertex_normals",
    "shade_vertices",
    "SEGMENT_COLORS",
    "DEFAULT_LIGHT",
    "segment_vertex_colors",
]

_KEY_BITS = 24  # face index bits in the packed z-buffer key
_KEY_MAX = torch.iinfo(torch.int64).max

DEFAULT_LIGHT = (-0.35, -0.25, -1.0)
"""The default light travel direction: from above, slightly in front (+x) and to the left (+y)."""


@dataclass
class Raster:
    """Z-buffer rasterisation of a mesh in C cameras.

    Attributes:
        face: (C, H, W) long, index of the visible face, -1 where no face covers the pixel.
        depth: (C, H, W) depth along the optical axis of the visible surface, +inf elsewhere.
        bary: (C, H, W, 3) perspective-correct barycentric coordinates of the pixel centre in
            the visible face (zeros where ``face == -1``).
    """

    face: torch.Tensor
    depth: torch.Tensor
    bary: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        """(C, H, W) bool silhouettes."""
        return self.face >= 0


def _uniform_size(rig: CameraRig) -> tuple[int, int]:
    w = int(rig.sizes[0, 0])
    h = int(rig.sizes[0, 1])
    if not bool((rig.sizes[:, 0] == w).all() and (rig.sizes[:, 1] == h).all()):
        raise ShapeError(
            f"render: every camera must have the same image size; got "
            f"{[tuple(int(x) for x in s) for s in rig.sizes]} for cameras {rig.names}"
        )
    return w, h


def _edge(ax, ay, bx, by, px, py):
    """Twice the signed area of (a, b, p) (broadcasting)."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def _rasterize_camera(uv: torch.Tensor, z: torch.Tensor, W: int, H: int, near: float,
                      cull_backfaces: bool = False) -> torch.Tensor:
    """Packed z-buffer keys (H*W,) of one camera: (quantised depth << 24) | face, or max.

    Each face is tested at the pixel centres of an s x s tile over its bounding box, with
    s = the larger bounding-box side (exact for s <= 16, the next power of two above), using
    precomputed screen-space planes for the barycentric coordinates and for 1/depth.
    """
    dev = uv.device
    F = uv.shape[0]
    if F >= 2 ** _KEY_BITS:
        raise ShapeError(f"render: at most {2 ** _KEY_BITS - 1} faces are supported, got {F}")
    keys = torch.full((H * W,), _KEY_MAX, dtype=torch.int64, device=dev)
    u, v = uv[..., 0], uv[..., 1]  # (F, 3)
    ok = (z > near).all(-1) & torch.isfinite(uv).all(-1).all(-1)
    x0 = torch.ceil(u.amin(-1)).clamp(min=0)
    x1 = torch.floor(u.amax(-1)).clamp(max=W - 1)
    y0 = torch.ceil(v.amin(-1)).clamp(min=0)
    y1 = torch.floor(v.amax(-1)).clamp(max=H - 1)
    ar = _edge(u[:, 0], v[:, 0], u[:, 1], v[:, 1], u[:, 2], v[:, 2])
    ok &= (x1 >= x0) & (y1 >= y0) & (ar.abs() > 1e-12)
    if cull_backfaces:
        # counter-clockwise seen from outside -> clockwise on screen (v points down): ar < 0
        ok &= ar < 0
    fidx = torch.nonzero(ok).squeeze(-1)
    if fidx.numel() == 0:
        return keys
    u, v, z, ar = u[fidx], v[fidx], z[fidx], ar[fidx]
    x0, x1, y0, y1 = x0[fidx], x1[fidx], y0[fidx], y1[fidx]
    # barycentric planes w_k = A_k px + B_k py + C_k (k = 0, 1) and 1/z = Az px + Bz py + Cz
    A0 = -(v[:, 2] - v[:, 1]) / ar
    B0 = (u[:, 2] - u[:, 1]) / ar
    C0 = -(A0 * u[:, 1] + B0 * v[:, 1])
    A1 = -(v[:, 0] - v[:, 2]) / ar
    B1 = (u[:, 0] - u[:, 2]) / ar
    C1 = -(A1 * u[:, 2] + B1 * v[:, 2])
    iz = 1.0 / z
    d0, d1 = iz[:, 0] - iz[:, 2], iz[:, 1] - iz[:, 2]
    Az, Bz, Cz = A0 * d0 + A1 * d1, B0 * d0 + B1 * d1, C0 * d0 + C1 * d1 + iz[:, 2]
    size = torch.maximum(x1 - x0, y1 - y0).to(torch.long) + 1
    cls = torch.where(size <= 16, size, 2 ** torch.ceil(torch.log2(size.to(torch.float64))).to(torch.long))
    for s in torch.unique(cls).tolist():
        sel = torch.nonzero(cls == s).squeeze(-1)
        chunk = max(1, (1 << 21) // (s * s))
        off = torch.arange(s, device=dev, dtype=uv.dtype)
        oy, ox = torch.meshgrid(off, off, indexing="ij")
        ox, oy = ox.reshape(1, -1), oy.reshape(1, -1)
        for start in range(0, sel.numel(), chunk):
            f = sel[start:start + chunk]
            px = x0[f, None] + ox  # (n, s*s)
            py = y0[f, None] + oy
            w0 = A0[f, None] * px + B0[f, None] * py + C0[f, None]
            w1 = A1[f, None] * px + B1[f, None] * py + C1[f, None]
            inside = torch.minimum(torch.minimum(w0, w1), 1.0 - w0 - w1) >= 0
            if bool(((x0[f] + s > W) | (y0[f] + s > H)).any()):
                inside &= (px < W) & (py < H)
            n_idx, k_idx = torch.nonzero(inside, as_tuple=True)
            if n_idx.numel() == 0:
                continue
            pxi, pyi = px[n_idx, k_idx], py[n_idx, k_idx]
            ff = f[n_idx]
            depth = 1.0 / (Az[ff] * pxi + Bz[ff] * pyi + Cz[ff])
            pix = pyi.to(torch.long) * W + pxi.to(torch.long)
            dq = (depth * 1e6).clamp(0, 2.0 ** 38).to(torch.int64)
            keys.scatter_reduce_(0, pix, (dq << _KEY_BITS) | fidx[ff], reduce="amin")
    return keys


def rasterize(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    rig: CameraRig,
    near: float = 0.05,
    cull_backfaces: bool = False,
) -> Raster:
    """Rasterise a triangle mesh into every camera with a z-buffer.

    Args:
        vertices: (V, 3) world vertices, metres.
        faces: (F, 3) vertex indices.
        rig: C cameras of one common image size (W, H).
        near: triangles with a corner closer than this (metres) to a camera are skipped.
        cull_backfaces: skip faces turned away from the camera (faces counter-clockwise seen
            from outside). About twice as fast and, for a closed mesh with consistent winding,
            the same silhouettes; keep False for open meshes or unknown winding.

    Returns:
        a :class:`Raster` with (C, H, W) face indices, depths and (C, H, W, 3) barycentrics,
        in the dtype and on the device of ``vertices``.
    """
    check_shape(vertices, ["V", "3"], "vertices")
    check_shape(faces, ["F", "3"], "faces")
    W, H = _uniform_size(rig)
    rig = rig.to(device=vertices.device, dtype=vertices.dtype)
    faces = faces.to(device=vertices.device, dtype=torch.long)
    uv, z = rig.project(vertices)  # (C, V, 2), (C, V)
    C = len(rig)
    face_out, depth_out, bary_out = [], [], []
    for c in range(C):
        uvf = uv[c][faces]  # (F, 3, 2)
        zf = z[c][faces]
        keys = _rasterize_camera(uvf, zf, W, H, near, cull_backfaces)
        hit = keys != _KEY_MAX
        fid = torch.where(hit, keys & ((1 << _KEY_BITS) - 1), torch.full_like(keys, -1))
        depth = torch.full((H * W,), math.inf, dtype=vertices.dtype, device=vertices.device)
        bary = torch.zeros(H * W, 3, dtype=vertices.dtype, device=vertices.device)
        pix = torch.nonzero(hit).squeeze(-1)
        if pix.numel():
            f = fid[pix]
            px = (pix % W).to(vertices.dtype)
            py = (pix // W).to(vertices.dtype)
            a, b, d = uvf[f, 0], uvf[f, 1], uvf[f, 2]
            ar = _edge(a[:, 0], a[:, 1], b[:, 0], b[:, 1], d[:, 0], d[:, 1])
            w0 = _edge(b[:, 0], b[:, 1], d[:, 0], d[:, 1], px, py) / ar
            w1 = _edge(d[:, 0], d[:, 1], a[:, 0], a[:, 1], px, py) / ar
            w = torch.stack([w0, w1, 1 - w0 - w1], -1) / zf[f]
            iz = w.sum(-1, keepdim=True)
            bary[pix] = w / iz
            depth[pix] = 1.0 / iz.squeeze(-1)
        face_out.append(fid.reshape(H, W))
        depth_out.append(depth.reshape(H, W))
        bary_out.append(bary.reshape(H, W, 3))
    return Raster(torch.stack(face_out), torch.stack(depth_out), torch.stack(bary_out))


def render_masks(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    rig: CameraRig,
    near: float = 0.05,
    cull_backfaces: bool = False,
) -> torch.Tensor:
    """Exact silhouettes of a mesh in every camera.

    Args:
        vertices: (V, 3) world vertices.
        faces: (F, 3) vertex indices.
        rig: C cameras of one common size (W, H).
        near: see :func:`rasterize`.
        cull_backfaces: see :func:`rasterize`.

    Returns:
        (C, H, W) bool masks: pixels whose centre lies in a projected triangle.
    """
    return rasterize(vertices, faces, rig, near, cull_backfaces).mask


def camera_silhouette(vertices: torch.Tensor, faces: torch.Tensor, camera: CameraRig) -> torch.Tensor:
    """The silhouette of a closed, outward-wound mesh in one camera, rasterised in float32.

    Args:
        vertices: (V, 3) world vertices.
        faces: (F, 3) vertex indices, counter-clockwise seen from outside (back faces are culled).
        camera: a one-camera rig.

    Returns:
        (H, W) bool mask.
    """
    return render_masks(vertices.float(), faces, camera.to(dtype=torch.float32), cull_backfaces=True)[0]


def silhouette_iou(vertices: torch.Tensor, faces: torch.Tensor, masks: torch.Tensor, rig: CameraRig,
                   valid) -> np.ndarray:
    """IoU (T, C) between a posed mesh's silhouette and observed masks, camera by camera.

    Args:
        vertices: (T, V, 3) posed mesh vertices per frame.
        faces: (F, 3) triangles.
        masks: (T, C, H, W) bool observed masks, camera c valid in ``[:h_c, :w_c]``.
        rig: the C cameras at the masks' resolution (``rig.sizes``).
        valid: (T,) bool frames to compare; the others stay NaN.

    Returns:
        (T, C) float64 numpy array.
    """
    from .silhouettes import mask_iou

    T, C = masks.shape[:2]
    out = np.full((T, C), np.nan)
    for c in range(C):
        cam = rig.select([c])
        w, h = int(cam.sizes[0, 0]), int(cam.sizes[0, 1])
        for f in range(T):
            if not valid[f]:
                continue
            m = camera_silhouette(vertices[f], faces, cam)
            obs = masks[f, c, :h, :w]
            out[f, c] = float(mask_iou(m[None], obs[None])[0])
    return out


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (..., V, 3).
        faces: (F, 3), counter-clockwise seen from outside.

    Returns:
        (..., V, 3) unit normals (zero for unreferenced vertices).
    """
    faces = faces.to(device=vertices.device, dtype=torch.long)
    a = vertices[..., faces[:, 0], :]
    b = vertices[..., faces[:, 1], :]
    c = vertices[..., faces[:, 2], :]
    fn = torch.linalg.cross(b - a, c - a, dim=-1)  # (..., F, 3), |fn| = 2 area
    n = torch.zeros_like(vertices)
    for k in range(3):
        n.index_add_(-2, faces[:, k], fn)
    return torch.nn.functional.normalize(n, dim=-1)


def shade_vertices(
    normals: torch.Tensor,
    colors: torch.Tensor,
    light_dir: torch.Tensor,
    ambient: float = 0.5,
) -> torch.Tensor:
    """Lambertian shading of per-vertex colours.

    Args:
        normals: (V, 3) unit outward normals.
        colors: (V, 3) albedo in [0, 1].
        light_dir: (3,) direction the light travels (from the light towards the scene).
        ambient: the fraction of the albedo seen by faces turned away from the light.

    Returns:
        (V, 3) shaded colours in [0, 1]: ``albedo * (ambient + (1-ambient) max(0, -n.l))``.
    """
    l = torch.nn.functional.normalize(light_dir.to(normals), dim=-1)
    lam = (-(normals * l).sum(-1)).clamp(min=0)
    return colors.to(normals) * (ambient + (1 - ambient) * lam).unsqueeze(-1)


# --------------------------------------------------------------------------- colours
SEGMENT_COLORS: dict[str, tuple[int, int, int]] = {
    "head": (224, 172, 140),
    "trunk": (40, 80, 190),
    "pelvis": (130, 35, 50),
    "left_upper_arm": (40, 80, 190),
    "right_upper_arm": (40, 80, 190),
    "left_forearm": (224, 172, 140),
    "right_forearm": (224, 172, 140),
    "left_hand": (224, 172, 140),
    "right_hand": (224, 172, 140),
    "left_thigh": (130, 35, 50),
    "right_thigh": (130, 35, 50),
    "left_shank": (130, 35, 50),
    "right_shank": (130, 35, 50),
    "left_foot": (30, 120, 60),
    "right_foot": (30, 120, 60),
}
"""RGB albedo per segment: skin (head, forearms, hands), a blue shirt, maroon trousers, green shoes.

Chosen to differ in chromaticity from the grey floor and the blue-grey walls, so that a shaded
body part is not mistaken for a shadow of the background by background subtraction."""


def segment_vertex_colors(labels: torch.Tensor, colors: dict[str, tuple[int, int, int]] | None = None) -> torch.Tensor:
    """Per-vertex albedo from segment labels.

    Args:
        labels: (V,) segment index per vertex (``names.SEGMENTS`` order).
        colors: segment name -> RGB 0..255; default :data:`SEGMENT_COLORS`.

    Returns:
        (V, 3) float64 albedo in [0, 1] on the device of ``labels``.
    """
    from .names import SEGMENTS

    colors = colors or SEGMENT_COLORS
    table = torch.tensor([colors.get(s, (128, 128, 128)) for s in SEGMENTS], dtype=torch.float64,
                         device=labels.device) / 255.0
    return table[labels.to(torch.long).clamp(0, len(SEGMENTS) - 1)]
