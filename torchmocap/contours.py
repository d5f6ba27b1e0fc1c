"""Silhouette contours as 3D rays (the pairing of rays with model points is in
:func:`torchmocap.track.correspond.ray_correspondences`).

A visual hull is consistent with every silhouette, and so is its *phantom* volume: with few
cameras the carve leaves wide regions (between the arms and the trunk, between the legs) that no
camera can tell from the body. Pairing model points with hull points, or every hull point with
the model, pulls the model into those regions. A silhouette's contour says something the hull
alone does not: the ray through each contour pixel grazes the body somewhere along its length
(the rim), though not at any particular depth. So each contour ray is paired with the posed model
point nearest to it among the points whose normal faces across the contour, towards the
background, and the pair's target is the foot of the perpendicular from that point onto the ray
(point-to-ray ICP; the target is recomputed with every correspondence step).

Conventions:
    - masks ``(T, C, H, W)`` bool, padded to the largest camera, camera c valid in
      ``[:h_c, :w_c]`` (``rig.sizes``); pixel ``(x, y)`` has its centre at integer coordinates
      (as in :mod:`torchmocap.hull`);
    - a contour pixel is a foreground pixel with a background 4-neighbour inside the image (the
      image border is not a contour: the body may continue beyond it); the ray goes through the
      pixel edge, half a pixel towards its background neighbours;
    - ``outward``: the unit world direction, perpendicular to the ray, in which the image
      direction towards the background points.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from .cameras import CameraRig
from .errors import check_shape


class ContourRays(NamedTuple):
    """Contour rays of T frames, padded to R per frame.

    Attributes:
        origins: (T, R, 3) ray origins (the camera centres).
        dirs: (T, R, 3) unit ray directions.
        outward: (T, R, 3) unit directions perpendicular to the ray, towards the background.
        valid: (T, R) bool, False on padding.
        camera: (T, R) long camera index of each ray (-1 on padding).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    outward: torch.Tensor
    valid: torch.Tensor
    camera: torch.Tensor

    def frame(self, t: int) -> "ContourRays":
        """The rays of frame ``t`` as a batch of one."""
        return ContourRays(*(x[t:t + 1] for x in self))

    def expand(self, B: int) -> "ContourRays":
        """A batch of one expanded to B (views, no copy), e.g. shared by B starts of a solve."""
        return ContourRays(*(x.expand(B, *x.shape[1:]) for x in self))


_NBR = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def _shift(x: torch.Tensor, dx: int, dy: int) -> torch.Tensor:
    """``out[..., y, x] = x[..., y + dy, x + dx]``, False outside."""
    H, W = x.shape[-2:]
    out = torch.zeros_like(x)
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    out[..., yd, xd] = x[..., ys, xs]
    return out


def contour_rays(masks: torch.Tensor, rig: CameraRig, max_per_camera: int = 100) -> ContourRays:
    """Rays through the contour pixels of every camera's silhouette, frame by frame.

    Args:
        masks: (T, C, H, W) bool silhouettes in the rig's camera order, at the rig's sizes.
        rig: the cameras (their sizes must fit in H x W).
        max_per_camera: contour pixels kept per camera and frame, evenly spaced along the
            raster order (all when fewer).

    Returns:
        :class:`ContourRays` with R = C * max_per_camera, on the rig's device and dtype.
    """
    check_shape(masks, ["T", str(len(rig)), "H", "W"], "masks")
    if max_per_camera < 1:
        raise ValueError(f"contour_rays: max_per_camera must be >= 1, got {max_per_camera}")
    T, C, H, W = masks.shape
    sizes = rig.sizes.long().cpu()
    if int(sizes[:, 0].max()) > W or int(sizes[:, 1].max()) > H:
        raise ValueError(f"contour_rays: masks are {W}x{H} but the rig's cameras are up to "
                         f"{int(sizes[:, 0].max())}x{int(sizes[:, 1].max())}")
    R = C * max_per_camera
    dev, dt = rig.K.device, rig.K.dtype
    origins = torch.zeros(T, R, 3, dtype=dt, device=dev)
    dirs = torch.zeros(T, R, 3, dtype=dt, device=dev)
    outward = torch.zeros(T, R, 3, dtype=dt, device=dev)
    valid = torch.zeros(T, R, dtype=torch.bool, device=dev)
    camera = torch.full((T, R), -1, dtype=torch.long, device=dev)
    for c in range(C):
        cam = rig.select([c])
        w_c, h_c = int(sizes[c, 0]), int(sizes[c, 1])
        for t in range(T):
            full = masks[t, c, :h_c, :w_c].bool()
            rows, cols = full.any(1).nonzero().flatten(), full.any(0).nonzero().flatten()
            if rows.numel() == 0:
                continue
            # the foreground's bounding box and one pixel around it (background, or outside)
            y0, y1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, h_c)
            x0, x1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, w_c)
            m = full[y0:y1, x0:x1]
            bg = ~m
            ox = torch.zeros(m.shape, device=m.device)
            oy = torch.zeros(m.shape, device=m.device)
            edge = torch.zeros_like(m)
            for dx, dy in _NBR:  # outside the image counts as neither foreground nor background
                b = _shift(bg, dx, dy)
                n = (dx * dx + dy * dy) ** 0.5
                ox += b * (dx / n)
                oy += b * (dy / n)
                if dx == 0 or dy == 0:
                    edge |= b
            edge &= m & ((ox * ox + oy * oy) > 1e-6)
            ys, xs = edge.nonzero(as_tuple=True)
            ys, xs = ys + y0, xs + x0
            n = xs.numel()
            if n == 0:
                continue
            if n > max_per_camera:
                keep = torch.linspace(0, n - 1, max_per_camera, device=xs.device).round().long()
                ys, xs = ys[keep], xs[keep]
                n = max_per_camera
            o = torch.stack([ox[ys - y0, xs - x0], oy[ys - y0, xs - x0]], -1).to(dev, dt)
            o = o / o.norm(dim=-1, keepdim=True)
            # the edge's expected place: a straight edge with outward normal o passes an edge
            # pixel's centre at a distance uniform in [0, max(|o_x|, |o_y|)) (one 4-neighbour step
            # along o crosses it), so half that, not half a pixel (0.35 px on a diagonal)
            px = torch.stack([xs, ys], -1).to(dev, dt) + 0.5 * o.abs().amax(-1, keepdim=True) * o
            both = torch.cat([px, px + o])  # the edge, and one pixel further out
            org, d = cam.pixel_to_ray(both[None])
            d0, d1 = d[0, :n], d[0, n:]
            w = d1 - (d1 * d0).sum(-1, keepdim=True) * d0
            w = torch.nn.functional.normalize(w, dim=-1)
            s = slice(c * max_per_camera, c * max_per_camera + n)
            origins[t, s] = org[0]
            dirs[t, s] = d0
            outward[t, s] = w
            valid[t, s] = True
            camera[t, s] = c
    return ContourRays(origins, dirs, outward, valid, camera)


def rays_near_hull(rays: ContourRays, hull: torch.Tensor, lengths: torch.Tensor | None,
                   tolerance: float) -> ContourRays:
    """Keep the rays that graze the visual hull: a true contour ray touches the carved volume
    (the hull is tangent to every silhouette's cone), while a ray from a blob that only one
    camera saw (a shadow, a segmentation error) was carved away by the others and passes off it.

    Args:
        rays: :class:`ContourRays` of T frames.
        hull: (T, N, 3) padded hull surface points.
        lengths: (T,) real points per frame (None: all N).
        tolerance: metres; a ray is kept when some hull point lies within this of its line.

    Returns:
        the rays with ``valid`` cleared on the others.
    """
    T, N = hull.shape[:2]
    f32 = torch.float32
    valid = rays.valid.clone()
    for t in range(T):
        n = N if lengths is None else int(lengths[t])
        if n == 0:
            valid[t] = False
            continue
        h = hull[t, :n].to(f32)
        for c in torch.unique(rays.camera[t][rays.valid[t]]).tolist():
            sel = (rays.camera[t] == c).nonzero().flatten()
            q = h - rays.origins[t, sel[0]].to(f32)
            along = rays.dirs[t, sel].to(f32) @ q.T  # (r, n)
            d2 = (q * q).sum(-1)[None, :] - along * along
            near = (d2 < tolerance ** 2) & (along > 0)
            valid[t, sel] &= near.any(-1).to(valid.device)
    return rays._replace(valid=valid)
