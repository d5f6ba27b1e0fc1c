"""A small, exact, batched-over-cameras mesh renderer for synthetic captures.

The renderer draws a triangle mesh into every camera of a :class:`~torchmocap.cameras.CameraRig`
with a torch z-buffer rasteriser (no OpenGL, CPU or GPU alike). It gives:

- exact silhouettes (C, H, W): a pixel is inside when its centre lies inside a projected
  triangle (union over all triangles, front- and back-facing);
- per-pixel face index, depth and perspective-correct barycentric coordinates;
- shaded colour frames: Lambertian (Gouraud) shading of per-vertex colours from one
  directional light, over a procedural, world-fixed background (a checkered floor and noisy
  walls), with an optional soft floor shadow that only darkens (same chromaticity);
- the background plates: the same scene without the body.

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
    "vertex_normals",
    "shade_vertices",
    "Scene",
    "make_scene",
    "background_plates",
    "floor_shadow",
    "render_frames",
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


# --------------------------------------------------------------------------- background
@dataclass
class Scene:
    """A procedural room seen by a rig: what every background pixel sees.

    Attributes:
        plates: (C, H, W, 3) uint8 RGB background (floor checker + wall noise), CPU.
        floor_xy: (C, H, W, 2) float32 world floor coordinates hit by each pixel's ray (NaN
            where the ray hits a wall instead), CPU.
        room_half: half the side of the square room, metres.
    """

    plates: torch.Tensor
    floor_xy: torch.Tensor
    room_half: float


def _value_noise(shape: tuple[int, int], gen: torch.Generator, octaves: int = 4) -> torch.Tensor:
    """(h, w) smooth noise in about [0, 1] from random lattices of increasing resolution."""
    h, w = shape
    out = torch.zeros(h, w, dtype=torch.float64)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        gh, gw = max(2, h >> (octaves - o + 1)), max(2, w >> (octaves - o + 1))
        lat = torch.rand(1, 1, gh, gw, generator=gen, dtype=torch.float64)
        up = torch.nn.functional.interpolate(lat, size=(h, w), mode="bicubic", align_corners=True)
        out += amp * up[0, 0]
        total += amp
        amp *= 0.5
    return (out / total).clamp(0, 1)


def _sample(tex: torch.Tensor, x: torch.Tensor, y: torch.Tensor, x_range, y_range) -> torch.Tensor:
    """Bilinear samples of a (ch, h, w) texture at world coordinates, (..., ch)."""
    gx = 2 * (x - x_range[0]) / (x_range[1] - x_range[0]) - 1
    gy = 2 * (y - y_range[0]) / (y_range[1] - y_range[0]) - 1
    grid = torch.stack([gx, gy], -1).reshape(1, 1, -1, 2).to(tex.dtype)
    s = torch.nn.functional.grid_sample(tex[None], grid, mode="bilinear", padding_mode="border",
                                        align_corners=True)
    return s[0, :, 0].T.reshape(*x.shape, tex.shape[0])


def make_scene(rig: CameraRig, seed: int = 0, room_half: float = 6.0, checker: float = 0.5) -> Scene:
    """Background plates of a procedural room, consistent across cameras.

    The room is a square of side ``2 room_half`` centred on the origin with vertical walls.
    The floor is a two-tone grey checker of ``checker``-metre squares with fine noise; the walls
    carry coloured smooth noise. Every pixel ray (lens distortion removed) is intersected with
    the floor or the walls, so the same world point has the same colour in every camera.

    Args:
        rig: C cameras of one common size (W, H).
        seed: the texture seed (deterministic).
        room_half: half the room side, metres; the cameras should stand inside.
        checker: floor checker square size, metres.

    Returns:
        a :class:`Scene` (float64 on the CPU).
    """
    W, H = _uniform_size(rig)
    rig = rig.to(device="cpu", dtype=torch.float64)
    gen = torch.Generator().manual_seed(int(seed))
    L = float(room_half)
    # textures: floor noise (1, 512, 512) over [-L, L]^2, walls (3, 160, 1024) over perimeter x [0, 2L]
    floor_noise = _value_noise((512, 512), gen)[None]
    wall_tex = torch.stack([_value_noise((160, 1024), gen) for _ in range(3)])
    wall_base = torch.tensor([0.62, 0.70, 0.76], dtype=torch.float64)
    C = len(rig)
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    pix = torch.stack([uu, vv], -1).reshape(1, -1, 2).expand(C, -1, -1)
    o, d = rig.pixel_to_ray(pix)  # (C, 3), (C, N, 3)
    o = o[:, None, :].expand_as(d)
    # floor hit
    dz = d[..., 2]
    s_floor = torch.where(dz < -1e-9, -o[..., 2] / dz.clamp(max=-1e-9), torch.full_like(dz, math.inf))
    # wall hit: the nearest positive crossing of x = +-L or y = +-L
    big = torch.full_like(dz, math.inf)
    s_wall = big.clone()
    for axis in (0, 1):
        for sign in (1.0, -1.0):
            da = d[..., axis]
            s = (sign * L - o[..., axis]) / torch.where(da.abs() < 1e-12, torch.full_like(da, 1e-12), da)
            s_wall = torch.where((s > 0) & (s < s_wall), s, s_wall)
    on_floor = s_floor < s_wall
    p_floor = o + s_floor.clamp(max=1e6).unsqueeze(-1) * d
    p_wall = o + s_wall.clamp(max=1e6).unsqueeze(-1) * d
    # floor colour: checker + noise
    fx, fy = p_floor[..., 0], p_floor[..., 1]
    chk = ((torch.floor(fx / checker) + torch.floor(fy / checker)) % 2).to(torch.float64)
    fn = _sample(floor_noise, fx, fy, (-L, L), (-L, L))[..., 0]
    g = 0.42 + 0.16 * chk + 0.08 * (fn - 0.5)
    floor_rgb = torch.stack([g, g * 0.98, g * 0.94], -1)
    # wall colour: perimeter coordinate along the walls, height z
    wx, wy, wz = p_wall[..., 0], p_wall[..., 1], p_wall[..., 2]
    ang = torch.atan2(wy, wx)  # a continuous perimeter parameter
    per = (ang + math.pi) / (2 * math.pi) * 8 * L
    wn = _sample(wall_tex, per, wz, (0.0, 8 * L), (0.0, 2 * L))
    lum = wn.mean(-1, keepdim=True)
    wall_rgb = (wall_base * (0.7 + 0.5 * lum) + 0.12 * (wn - lum)).clamp(0, 1)
    wall_rgb = torch.where((wz < 0.1).unsqueeze(-1), torch.full_like(wall_rgb, 0.25), wall_rgb)  # skirting
    plates = torch.where(on_floor.unsqueeze(-1), floor_rgb, wall_rgb).clamp(0, 1)
    floor_xy = torch.where(on_floor.unsqueeze(-1), p_floor[..., :2], torch.full_like(p_floor[..., :2], math.nan))
    plates = (plates * 255).round().clamp(0, 255).to(torch.uint8)
    return Scene(plates.reshape(C, H, W, 3), floor_xy.reshape(C, H, W, 2).to(torch.float32), L)


def background_plates(scene: Scene) -> np.ndarray:
    """(C, H, W, 3) uint8 RGB plates of a :class:`Scene` (a copy)."""
    return scene.plates.numpy().copy()


def floor_shadow(
    vertices: torch.Tensor,
    light_dir: torch.Tensor,
    room_half: float,
    resolution: float = 0.02,
    blur: float = 0.06,
) -> torch.Tensor:
    """A soft shadow map of a mesh on the floor, cast by a directional light.

    The vertices are projected along the light onto z = 0, splatted into a grid over the
    room, closed and Gaussian-blurred.

    Args:
        vertices: (V, 3) world vertices (a dense mesh: vertex spacing below ~3 cm).
        light_dir: (3,) light travel direction with a negative z.
        room_half: the grid covers [-room_half, room_half]^2.
        resolution: grid cell size, metres.
        blur: Gaussian sigma of the penumbra, metres.

    Returns:
        (n, n) float64 shadow amount in [0, 1] over the floor (row = y, column = x).
    """
    import cv2

    l = torch.nn.functional.normalize(light_dir.to(torch.float64).cpu(), dim=-1)
    if float(l[2]) >= -1e-6:
        raise ValueError(f"floor_shadow: light_dir must point downwards (z < 0), got {l.tolist()}")
    v = vertices.detach().to(torch.float64).cpu()
    p = v - (v[:, 2:3] / l[2]) * l  # on z = 0
    n = int(math.ceil(2 * room_half / resolution))
    ij = torch.floor((p[:, :2] + room_half) / resolution).to(torch.long)
    ok = ((ij >= 0) & (ij < n)).all(-1) & (v[:, 2] > -1e-3)
    grid = np.zeros((n, n), np.uint8)
    ij = ij[ok].numpy()
    grid[ij[:, 1], ij[:, 0]] = 255
    k = max(1, int(round(0.03 / resolution)))
    grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)))
    sig = max(blur / resolution, 0.5)
    sm = cv2.GaussianBlur(grid.astype(np.float32) / 255.0, (0, 0), sig)
    return torch.from_numpy(sm.astype(np.float64)).clamp(0, 1)


def render_frames(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    rig: CameraRig,
    scene: Scene,
    vertex_colors: torch.Tensor,
    light_dir: torch.Tensor | None = None,
    ambient: float = 0.5,
    shadow_strength: float = 0.0,
    raster: Raster | None = None,
    cull_backfaces: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Shaded colour frames of a mesh over the scene's background, in every camera.

    Args:
        vertices: (V, 3) world vertices of the posed mesh.
        faces: (F, 3) vertex indices, counter-clockwise seen from outside (for the normals).
        rig: C cameras (the same rig as ``scene``).
        scene: the background from :func:`make_scene`.
        vertex_colors: (V, 3) albedo in [0, 1].
        light_dir: (3,) light travel direction; default :data:`DEFAULT_LIGHT`.
        ambient: see :func:`shade_vertices`.
        shadow_strength: 0 = no shadow; else the floor is darkened by up to this fraction
            under the body's soft shadow (a multiplicative darkening, same chromaticity).
        raster: a precomputed :func:`rasterize` result for these vertices, if any.
        cull_backfaces: passed to :func:`rasterize` when ``raster`` is None.

    Returns:
        frames (C, H, W, 3) uint8 RGB and masks (C, H, W) bool (numpy).
    """
    if light_dir is None:
        light_dir = DEFAULT_LIGHT
    dt = vertices.dtype
    light_dir = torch.as_tensor(light_dir).to(device=vertices.device, dtype=dt)
    if raster is None:
        raster = rasterize(vertices, faces, rig, cull_backfaces=cull_backfaces)
    faces = faces.to(device=vertices.device, dtype=torch.long)
    if tuple(scene.plates.shape[:3]) != tuple(raster.face.shape):
        raise ShapeError(
            f"render_frames: the scene has plates {tuple(scene.plates.shape[:3])} (C, H, W) but the "
            f"rig renders {tuple(raster.face.shape)}; build the scene with make_scene(rig)"
        )
    frames = scene.plates.numpy().copy()  # (C, H, W, 3) uint8
    if shadow_strength > 0:
        sm = floor_shadow(vertices, light_dir, scene.room_half).numpy()
        n = sm.shape[0]
        res = 2 * scene.room_half / n
        fxy = scene.floor_xy.numpy()
        flat = frames.reshape(-1, 3)
        fl = np.flatnonzero(np.isfinite(fxy[..., 0]).reshape(-1))
        xy = fxy.reshape(-1, 2)[fl]
        ij = np.clip(np.floor((xy + scene.room_half) / res).astype(np.int64), 0, n - 1)
        s = sm[ij[:, 1], ij[:, 0]]
        keep = s > 1e-3
        fl, s = fl[keep], s[keep]
        dark = flat[fl].astype(np.float32) * (1.0 - shadow_strength * s[:, None]).astype(np.float32)
        flat[fl] = np.clip(np.round(dark), 0, 255).astype(np.uint8)
    mask = raster.mask
    pix = torch.nonzero(mask.reshape(-1)).squeeze(-1)
    if pix.numel():
        normals = vertex_normals(vertices, faces)
        shaded = shade_vertices(normals, vertex_colors.to(vertices), light_dir, ambient)  # (V, 3)
        f = raster.face.reshape(-1)[pix]
        bary = raster.bary.reshape(-1, 3)[pix]
        col = (shaded[faces[f]] * bary.unsqueeze(-1)).sum(-2)
        col = (col * 255).round().clamp(0, 255).to(torch.uint8).cpu().numpy()
        frames.reshape(-1, 3)[pix.cpu().numpy()] = col
    return frames, mask.cpu().numpy()
