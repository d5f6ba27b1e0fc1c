"""The synthetic scene: a procedural room around the subject and shaded colour frames.

Built on the rasteriser of :mod:`torchmocap.render`, for :func:`torchmocap.synthetic.synth.synthesize`:

- :func:`make_scene`: background plates of a procedural, world-fixed room (a checkered floor
  and noisy walls) seen by every camera of a rig, and the floor point each pixel sees;
- :func:`background_plates`: the same scene without the body;
- :func:`floor_shadow`: a soft shadow map of the body on the floor (a directional light);
- :func:`render_frames`: shaded colour frames of the posed mesh over the plates, with an optional
  soft floor shadow that only darkens (same chromaticity), and the exact masks.

Convention:
    World frame Z up, metres, floor z = 0; OpenCV cameras; images (C, H, W, 3) RGB uint8; every
    camera of a rig the same image size (see :mod:`torchmocap.render`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..cameras import CameraRig
from ..errors import ShapeError
from ..render import DEFAULT_LIGHT, Raster, _uniform_size, rasterize, shade_vertices, vertex_normals

__all__ = [
    "Scene",
    "make_scene",
    "background_plates",
    "floor_shadow",
    "render_frames",
]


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


def make_scene(rig: CameraRig, seed: int = 0, room_half: float = 6.0, checker: float = 0.5,
               floor_gain: float = 1.0) -> Scene:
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
        floor_gain: the floor colour is multiplied by this (e.g. 0.35: a dark floor; 1: unchanged).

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
    if floor_gain != 1.0:
        floor_rgb = floor_rgb * float(floor_gain)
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
