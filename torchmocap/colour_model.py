"""Colour model of the subject: recovers the parts of a silhouette that match the background.

Plate subtraction (:func:`torchmocap.silhouettes.subtract_background`) decides each pixel alone
with fixed thresholds, so clothes that look like the background behind them (a white shirt in
front of a pale wall, a grey torso darker than the wall that reads as its shadow) come out in
fragments or with a hole, and the visual hull, an intersection, then loses that part in every
camera. :func:`refine_with_colour_model` takes the plate-subtraction masks as a starting point
and re-decides a bounded band around them with a two-label energy, each time minimised exactly
by a graph cut: the GrabCut scheme (Rother, Kolmogorov & Blake, "GrabCut", SIGGRAPH 2004) on the
contrast-sensitive Potts energy of Boykov & Jolly (ICCV 2001), with the background term taken
per pixel from the plate instead of from a colour histogram of the background.

Energy, in nats, over the pixels of the band (every term a negative log-likelihood):

- **Subject**: a Gaussian mixture over RGB (``components`` full-covariance components, hard EM
  as in GrabCut, deterministic initialisation) learnt from the *confident* foreground, the
  input mask eroded by ``confident_erosion`` pixels, pooled over the B frames of one camera,
  then re-learnt from the previous cut (GrabCut's iterations, ``iterations`` cuts in all).
  Mixed with a uniform density over the RGB cube (weight :data:`FOREGROUND_OUTLIER`): a colour
  the mixture has not seen can still be the subject's.
- **Background, per pixel, from the plate**: the frame colour is the plate's plus Gaussian
  noise. Its mean and full 3×3 covariance are estimated from the image: the frame-minus-plate
  residuals of all pixels away from the mask, pooled over the camera's frames, robustly (a
  per-channel median and MAD, then the moments of the samples within 4 MADs); the only fixed
  number is a floor of half a uint8 step (quantisation). Mixed with a uniform density (weight
  :data:`BACKGROUND_OUTLIER`).
- **Background where the surroundings say so** (learnt from the background around the subject):
  each pixel of the band and of a ring of sure background just outside it is classified as a
  cast shadow (the plate darkened by a ratio in [``shadow_min_ratio``, 1] with its
  chromaticity kept plus the same noise, integrated exactly over the ratio: Horprasert, Harwood
  & Davis, ICCV FRAME-RATE workshop 1999) or as changed (explained neither by the plate nor by
  a shadow). A connected region of shadowed or changed pixels that reaches the ring continues
  beyond the subject's reach, so it is the background's: there, and wherever ``shadow_mask``
  says shadows may fall (e.g. the floor, :func:`floor_mask`), the background likelihood gets a
  shadow component (weight ``shadow_weight``) and a Gaussian mixture of the changed ring
  pixels' colours (weight ``background_colour_weight``). Elsewhere a darkened plate is taken
  for the subject: a camouflaged torso is, pixel by pixel, exactly a shadow on the wall.
- **Smoothness**: ``smoothness`` · exp(−β‖I_p − I_q‖²) / ‖p − q‖ on the 8-neighbourhood, with
  β = 1 / (2 ⟨‖I_p − I_q‖²⟩) over the region (GrabCut's pairwise term; colours in [0, 1]).
- **Hard constraints**: the confident foreground stays foreground; the pixels farther than
  ``band`` × the subject's size from the mask keep their input value, except in the regions
  this band encloses (a lost torso's middle, behind the gaps where the upper arms were). The
  cut runs on the bounding box of the band only and is exact (``scipy.sparse.csgraph.
  maximum_flow``, Dinic's algorithm, on capacities rounded to 1/64 nat); with the mixtures'
  deterministic fits, the same input gives the same masks.

Why not ``cv2.grabCut`` itself: its background term is one colour mixture of the whole
background, and in the camouflage case that is exactly the colour of the lost part; it cannot
take a per-pixel term from the plate; and its k-means++ initialisation draws on OpenCV's random
number generator.

Conventions: as :mod:`torchmocap.silhouettes`: frames ``(B, C, 3, H, W)`` RGB, ``uint8`` in
[0, 255] or floating point in [0, 1]; plates ``(C, 3, H, W)`` or ``(B, C, 3, H, W)`` in either
unit; masks ``(B, C, H, W)`` bool, True on the person. Colours are handled in [0, 1] units.
Everything runs on the CPU (NumPy, OpenCV, SciPy), camera by camera; the masks come back on the
masks' device.

Use it after the thresholds and before the component selection, since the clean-up's
largest-component rule drops the head and the forearms once a lost torso no longer joins them
to the legs::

    raw = subtract_background(frames, plate, component_ratio=0.0)     # every component kept
    masks = clean_masks(refine_with_colour_model(frames, plate, raw, shadow_mask=floor_mask(rig)))

Limits: inside the band, anything that does not match the plate and does not continue past
the band is attached to the subject, so a short cast shadow off the floor (or on a floor that
``shadow_mask`` does not cover), a wall shadow ending close to the subject, or a moved object
touching it within the band, is added; and a camouflaged part seen against a shadow zone (a
torso in front of the floor where ``shadow_mask`` is given) is not recovered.
docs/silhouettes.md ("Colour model") has the measurements.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import breadth_first_order, maximum_flow
from scipy.special import log_ndtr

from .errors import ConfigError, ShapeError

__all__ = ["BACKGROUND_OUTLIER", "FOREGROUND_OUTLIER", "floor_mask", "graph_cut", "refine_with_colour_model"]

#: Weight of the uniform density (over the RGB cube [0, 1]³) in the subject's colour model:
#: a pixel that matches neither the plate nor a learnt subject colour costs −log(0.05) = 3.0 nats
#: as foreground against −log(0.01) = 4.6 nats as background, so inside the band a pixel that
#: is not the plate is taken for the subject unless the smoothness term says otherwise.
FOREGROUND_OUTLIER = 0.05

#: Weight of the uniform density in the background model (anything the plate does not explain:
#: a moved object, a specular highlight).
BACKGROUND_OUTLIER = 0.01

_LOG_2PI = math.log(2.0 * math.pi)
_NEIGHBOURS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, 1.0 / math.sqrt(2.0)), (1, -1, 1.0 / math.sqrt(2.0)))
_CAP_SCALE = 64.0  # integer capacities for scipy's max-flow: 1/64 nat resolution
_MAX_GMM_SAMPLES = 20000  # samples per mixture fit (an even stride over the pooled pixels)
_MAX_NOISE_SAMPLES = 200000  # residual samples of the noise estimate
_NOISE_FLOOR = (0.5 / 255.0) ** 2  # variance floor: half a uint8 step
_GMM_REG = (1.0 / 255.0) ** 2  # covariance regulariser of the mixtures
_EVIDENCE_NATS = 2.0  # a ring pixel is a shadow when that model wins by this many nats
_EVIDENCE_PIXELS = 3  # ring pixels a shadowed / changed region needs to count as background


# --------------------------------------------------------------------------------------------
# Gaussian mixtures (deterministic hard EM, as GrabCut)
# --------------------------------------------------------------------------------------------

class _GMM:
    """A full-covariance Gaussian mixture over RGB."""

    def __init__(self, weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> None:
        self.log_w = np.log(weights)
        self.means = means
        chol = np.linalg.cholesky(covs)
        self.whiten = np.linalg.inv(chol)  # z = L⁻¹ (x − μ) has unit covariance
        self.log_norm = -np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1) - 1.5 * _LOG_2PI

    def component_log_pdf(self, x: np.ndarray) -> np.ndarray:
        """(N, K) log weight + log density of each component at the (N, 3) colours."""
        out = np.empty((x.shape[0], len(self.log_w)))
        for k in range(len(self.log_w)):
            z = (x - self.means[k]) @ self.whiten[k].T
            out[:, k] = self.log_w[k] + self.log_norm[k] - 0.5 * np.einsum("ij,ij->i", z, z)
        return out

    def log_pdf(self, x: np.ndarray) -> np.ndarray:
        """(N,) log density of the mixture."""
        c = self.component_log_pdf(x)
        m = c.max(1)
        return m + np.log(np.exp(c - m[:, None]).sum(1))


def _subsample(x: np.ndarray, n_max: int) -> np.ndarray:
    return x if x.shape[0] <= n_max else x[:: int(math.ceil(x.shape[0] / n_max))]


def _fit_gmm(x: np.ndarray, k: int, rounds: int = 4) -> _GMM | None:
    """Deterministic mixture of (N, 3) colours: k equal-count slices along the principal axis,
    then ``rounds`` of hard assignment and re-estimation (GrabCut's learning step). None when
    there is no sample."""
    x = _subsample(x, _MAX_GMM_SAMPLES)
    n = x.shape[0]
    if n == 0:
        return None
    k = max(1, min(k, n // 20))
    mu = x.mean(0)
    labels = np.zeros(n, np.int64)
    if k > 1:
        _, _, vt = np.linalg.svd(x - mu, full_matrices=False)
        order = np.argsort((x - mu) @ vt[0], kind="stable")
        labels[order] = np.arange(n) * k // n
    eye = _GMM_REG * np.eye(3)
    gmm = None
    for r in range(rounds + 1):
        w, m, c = [], [], []
        for j in range(int(labels.max()) + 1):
            xj = x[labels == j]
            if xj.shape[0] < 4:
                continue
            mj = xj.mean(0)
            d = xj - mj
            w.append(xj.shape[0])
            m.append(mj)
            c.append(d.T @ d / xj.shape[0] + eye)
        if not w:  # fewer than 4 samples in every slice
            d = x - mu
            w, m, c = [n], [mu], [d.T @ d / n + eye]
        w = np.asarray(w, np.float64)
        gmm = _GMM(w / w.sum(), np.asarray(m), np.asarray(c))
        if r == rounds or len(w) == 1:
            break
        labels = gmm.component_log_pdf(x).argmax(1)
    return gmm


# --------------------------------------------------------------------------------------------
# background: plate noise and cast shadows
# --------------------------------------------------------------------------------------------

def _noise_model(residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean (3,) and covariance (3, 3) of (N, 3) frame-minus-plate residuals: per-channel
    median and MAD, then the mean and covariance of the samples within 4 MADs in every channel,
    plus the quantisation floor."""
    residuals = _subsample(residuals, _MAX_NOISE_SAMPLES)
    if residuals.shape[0] < 10:
        return np.zeros(3), 16.0 * _NOISE_FLOOR * np.eye(3)
    med = np.median(residuals, 0)
    dev = np.abs(residuals - med)
    scale = np.sqrt((1.4826 * np.median(dev, 0)) ** 2 + _NOISE_FLOOR)
    inliers = residuals[(dev <= 4.0 * scale).all(1)]
    if inliers.shape[0] < 10:
        inliers = residuals
    mean = inliers.mean(0)
    d = inliers - mean
    return mean, d.T @ d / d.shape[0] + _NOISE_FLOOR * np.eye(3)


def _log_ndtr_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """log(Φ(b) − Φ(a)) for a <= b, stable in both tails."""
    upper = a > 0  # both in the upper tail: Φ(b) − Φ(a) = Φ(−a) − Φ(−b)
    hi = np.where(upper, log_ndtr(-a), log_ndtr(b))
    lo = np.where(upper, log_ndtr(-b), log_ndtr(a))
    return hi + np.log1p(-np.exp(np.minimum(lo - hi, -1e-12)))


def _plate_log_pdfs(f: np.ndarray, p: np.ndarray, mean: np.ndarray, chol: np.ndarray,
                    shadow_min_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Log densities of (N, 3) frame colours under the plate model N(f; p + mean, Σ) and under
    the shadow model: f − mean = a·p + noise with the brightness ratio a uniform in
    [shadow_min_ratio, 1] (the noise integrated along a, exactly)."""
    log_norm = -np.log(np.diag(chol)).sum() - 1.5 * _LOG_2PI
    whiten = np.linalg.inv(chol).T
    u = (f - mean) @ whiten  # whitened colours (N, 3)
    v = p @ whiten
    z = u - v
    log_plate = log_norm - 0.5 * np.einsum("ij,ij->i", z, z)
    vv = np.einsum("ij,ij->i", v, v) + 1e-12
    a_star = np.einsum("ij,ij->i", u, v) / vv
    perp = u - a_star[:, None] * v
    vn = np.sqrt(vv)
    lo = shadow_min_ratio
    log_shadow = (log_norm - 0.5 * np.einsum("ij,ij->i", perp, perp) + 0.5 * _LOG_2PI - np.log(vn)
                  + _log_ndtr_diff(vn * (lo - a_star), vn * (1.0 - a_star)) - math.log(1.0 - lo))
    return log_plate, log_shadow


# --------------------------------------------------------------------------------------------
# graph cut
# --------------------------------------------------------------------------------------------

def _disc(r: int) -> np.ndarray:
    """(2r+1, 2r+1) uint8 structuring element, 1 where x² + y² <= r² (as silhouettes.disk_kernel)."""
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy <= r * r).astype(np.uint8)


def _fill(m: np.ndarray) -> np.ndarray:
    """(h, w) uint8 mask with its holes (8-connected background not reaching the border) filled."""
    flood = np.pad((m == 0).astype(np.uint8), 1, constant_values=1)
    _, lab = cv2.connectedComponents(flood, connectivity=8)
    return (lab[1:-1, 1:-1] != lab[0, 0]).astype(np.uint8)


def _pairs(h: int, w: int, dy: int, dx: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices (p, q) of the pixel pairs q = p + (dy, dx) inside an h × w grid."""
    idx = np.arange(h * w).reshape(h, w)
    x0, x1 = max(0, -dx), w - max(0, dx)
    return idx[0:h - dy, x0:x1].ravel(), idx[dy:h, x0 + dx:x1 + dx].ravel()


def _potts_weights(img: np.ndarray, smoothness: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(p, q, w_pq) of the 8-neighbourhood of an (h, w, 3) image: GrabCut's contrast-sensitive
    Potts weights smoothness · exp(−β ‖I_p − I_q‖²) / dist, β = 1 / (2 ⟨‖I_p − I_q‖²⟩)."""
    h, w = img.shape[:2]
    flat = img.reshape(h * w, -1)
    out, total, count = [], 0.0, 0
    for dy, dx, inv_dist in _NEIGHBOURS:
        p, q = _pairs(h, w, dy, dx)
        sq = ((flat[p] - flat[q]) ** 2).sum(1)
        total += float(sq.sum())
        count += sq.size
        out.append((p, q, sq, inv_dist))
    beta = count / (2.0 * total) if total > 0 else 0.0
    return [(p, q, smoothness * inv_dist * np.exp(-beta * sq)) for p, q, sq, inv_dist in out]


def graph_cut(cost_fg: np.ndarray, cost_bg: np.ndarray, fixed: np.ndarray,
              pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Exact minimiser of a binary energy on a pixel grid.

    E(l) = Σ_p cost_{l_p}(p) + Σ_(p,q) w_pq [l_p ≠ l_q], over the labellings that keep the fixed
    pixels. Capacities are rounded to 1/64 (the energy's unit), then the minimum cut comes from
    ``scipy.sparse.csgraph.maximum_flow`` (Dinic) and a breadth-first search of the residual graph.

    Args:
        cost_fg, cost_bg: (h, w) costs of labelling each pixel foreground / background (any
            value on fixed pixels).
        fixed: (h, w) int8: 0 free, 1 fixed foreground, 2 fixed background.
        pairs: (p, q, w_pq) flat pixel indices and weights >= 0 of the neighbour pairs.

    Returns:
        (h, w) bool, True on the foreground: the source side of the minimum cut (the smallest
        minimiser where several exist).
    """
    h, w = fixed.shape
    fixed = fixed.ravel().copy()
    # A pixel whose unary preference exceeds the total weight of its pairs takes the preferred
    # label in every minimiser (changing it alone lowers any labelling's energy): fix it.
    incident = np.zeros(h * w)
    for p, q, wt in pairs:
        incident += np.bincount(p, wt, h * w) + np.bincount(q, wt, h * w)
    pref = cost_fg.ravel() - cost_bg.ravel()
    free0 = fixed == 0
    fixed[free0 & (pref > incident)] = 2
    fixed[free0 & (-pref > incident)] = 1
    free = fixed == 0
    out = fixed == 1
    n = int(free.sum())
    if n == 0:
        return out.reshape(h, w)
    node = np.full(h * w, -1, np.int64)
    node[free] = np.arange(n)
    t_fg = cost_fg.ravel()[free].astype(np.float64)
    t_bg = cost_bg.ravel()[free].astype(np.float64)
    rows, cols, caps = [], [], []
    for p, q, wt in pairs:
        both = free[p] & free[q]
        rows.append(node[p[both]])
        cols.append(node[q[both]])
        caps.append(wt[both])
        for a, b in ((p, q), (q, p)):  # a free pixel beside a fixed one: the pair becomes a unary
            sel = free[a] & (fixed[b] == 1)
            t_bg += np.bincount(node[a[sel]], wt[sel], n)
            sel = free[a] & (fixed[b] == 2)
            t_fg += np.bincount(node[a[sel]], wt[sel], n)
    base = np.minimum(t_fg, t_bg)
    s, t = n, n + 1  # source = foreground: cutting s->p (p background) costs t_bg
    r = np.concatenate(rows + cols + [np.full(n, s), np.arange(n)])
    c = np.concatenate(cols + rows + [np.arange(n), np.full(n, t)])
    v = np.rint(np.concatenate(caps + caps + [t_bg - base, t_fg - base]) * _CAP_SCALE)
    keep = v > 0
    g = sp.csr_matrix((v[keep].astype(np.int32), (r[keep], c[keep])), shape=(n + 2, n + 2))
    g.sum_duplicates()
    flow = maximum_flow(g, s, t, method="dinic").flow
    residual = (g - flow).tocsr()
    residual.data = (residual.data > 0).astype(np.int8)
    residual.eliminate_zeros()
    side = np.zeros(n + 2, bool)
    side[breadth_first_order(residual, s, directed=True, return_predecessors=False)] = True
    out[free] = side[:n]
    return out.reshape(h, w)


# --------------------------------------------------------------------------------------------
# public
# --------------------------------------------------------------------------------------------

def _check_image(x: torch.Tensor, name: str) -> None:
    """uint8 in [0, 255] or floating point in [0, 1]."""
    if x.dtype == torch.uint8:
        return
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected uint8 in [0, 255] or floating point in [0, 1], got {x.dtype}")
    if x.numel() and (x.amin() < -1e-3 or x.amax() > 1.0 + 1e-3):
        raise ValueError(
            f"{name}: floating-point images must lie in [0, 1], got values in "
            f"[{x.amin().item():.3g}, {x.amax().item():.3g}] (divide uint8-range floats by 255)"
        )


def _unit_numpy(x: torch.Tensor) -> np.ndarray:
    """One (3, H, W) image as float32 NumPy in [0, 1] (uint8 / 255, floats as they are)."""
    x = x.detach().cpu()
    if x.dtype == torch.uint8:
        return x.numpy().astype(np.float32) / np.float32(255.0)
    return x.to(torch.float32).numpy()


def _check_options(confident_erosion, band, iterations, components, smoothness, shadow_weight,
                   shadow_min_ratio, background_colour_weight, min_component_ratio) -> None:
    for name, value in (("confident_erosion", confident_erosion), ("iterations", iterations),
                        ("components", components)):
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= (1 if name == "components" else 0)):
            low = 1 if name == "components" else 0
            raise ConfigError(f"refine_with_colour_model: {name} must be an integer >= {low}, got {value!r}")
    for name, value, lo, hi in (("band", band, 0.0, math.inf), ("smoothness", smoothness, 0.0, math.inf),
                                ("shadow_weight", shadow_weight, 0.0, 1.0),
                                ("shadow_min_ratio", shadow_min_ratio, 0.0, 1.0 - 1e-6),
                                ("background_colour_weight", background_colour_weight, 0.0, 1.0),
                                ("min_component_ratio", min_component_ratio, 0.0, 1.0)):
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                and lo <= value <= hi):
            raise ConfigError(f"refine_with_colour_model: {name} must be a number in [{lo}, {hi}], got {value!r}")
    if shadow_weight + background_colour_weight > 1.0:
        raise ConfigError(
            "refine_with_colour_model: shadow_weight + background_colour_weight must be <= 1, got "
            f"{shadow_weight} + {background_colour_weight}"
        )


def _seed(mask: np.ndarray, min_component_ratio: float) -> np.ndarray:
    """The components of a (H, W) mask with at least ``min_component_ratio`` of the largest's area
    (8-connected)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2 or min_component_ratio <= 0:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = area >= min_component_ratio * area.max()
    return keep[lab]


def refine_with_colour_model(
    frames: torch.Tensor,
    plates: torch.Tensor,
    masks: torch.Tensor,
    *,
    confident_erosion: int = 2,
    band: float = 0.15,
    iterations: int = 2,
    components: int = 5,
    smoothness: float = 2.0,
    shadow_weight: float = 0.5,
    shadow_min_ratio: float = 0.4,
    background_colour_weight: float = 0.1,
    min_component_ratio: float = 0.01,
    shadow_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Recover the parts of plate-subtraction silhouettes whose colour matches the background.

    Per camera, a colour model of the subject is learnt from the confident foreground of all
    B frames and a graph cut re-decides a band around each mask against per-pixel background
    likelihoods from the plate (the module docstring has the energy).

    Args:
        frames: ``(B, C, 3, H, W)`` RGB, ``uint8`` in [0, 255] or floating point in [0, 1].
        plates: ``(C, 3, H, W)`` (one plate per camera) or ``(B, C, 3, H, W)``, in either unit.
        masks: ``(B, C, H, W)`` bool (or numeric, non-zero = person): plate-subtraction masks,
            best taken before the component selection (``component_ratio=0.0``).
        confident_erosion: the confident foreground is the mask eroded by a disc of this many
            pixels (not at the image border); it is never removed. 2 px clears the mixed,
            blurred or compressed pixels along an outline.
        band: pixels up to ``band`` × the subject's size (the longer side of the bounding box of
            the mask's central 99 % of pixels, per image) from the mask, and the regions this
            band encloses (up to gaps narrower than half its width), may change; the others keep
            their input value. 0.15 (26 cm on a 1.75 m subject) recovers a torso lost between
            the head and the legs; 0.10 recovered less (docs/silhouettes.md).
        iterations: graph cuts, each after (re-)learning the subject's colours from the previous
            cut (the first from the confident foreground). 0 returns the masks unchanged; the
            second cut recovers the edges of a lost part whose colour the first one taught.
        components: Gaussian components of the subject's colour mixture (GrabCut's 5), and of the
            background-colour mixture.
        smoothness: weight of the contrast-sensitive Potts term, nats per pixel of outline
            across equal colours.
        shadow_weight: share of the cast-shadow model in the background likelihood inside the
            shadow zones (shadowed regions reaching past the band, and ``shadow_mask``); 0 turns
            shadows off.
        shadow_min_ratio: the darkest brightness ratio to the plate still taken as a shadow (as
            ``SilhouetteParams.shadow_min_ratio``).
        background_colour_weight: share, inside the changed zones (regions unexplained by the
            plate that reach past the band), of a colour mixture of the changed ring pixels.
        min_component_ratio: components of the mask smaller than this fraction of the image's
            largest one take no part: no band around them, no confident pixels, no say in the
            subject's size (noise specks). They are re-decided when they lie in another
            component's band, else returned as they came.
        shadow_mask: ``(C, H, W)`` or ``(B, C, H, W)`` bool, where cast shadows may fall (the
            floor: :func:`floor_mask`), added to the shadow zones found from the surroundings;
            None (default): those alone. Pass it when the subject casts shadows: a shadow that
            ends within the band is otherwise added to the subject.

    Returns:
        ``(B, C, H, W)`` bool on the device of ``masks``: the input outside the bands, the cut
        inside; always a superset of the confident foreground. Empty masks come back empty
        (and with ``iterations=0`` every mask comes back as it was).

    Raises:
        ShapeError: an argument of the wrong shape (the message names it).
        TypeError, ValueError: images of another dtype, or floats outside [0, 1].
        ConfigError: an option out of range.
    """
    _check_options(confident_erosion, band, iterations, components, smoothness, shadow_weight,
                   shadow_min_ratio, background_colour_weight, min_component_ratio)
    for name, x in (("frames", frames), ("plates", plates), ("masks", masks)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if frames.dim() != 5 or frames.shape[2] != 3:
        raise ShapeError(f"frames: expected shape (B, C, 3, H, W), got {tuple(frames.shape)}")
    B, C, _, H, W = frames.shape
    if plates.shape not in ((C, 3, H, W), (B, C, 3, H, W)):
        raise ShapeError(
            f"plates: expected shape (C, 3, H, W) = {(C, 3, H, W)} or (B, C, 3, H, W) = {(B, C, 3, H, W)} "
            f"like frames, got {tuple(plates.shape)}"
        )
    if masks.shape != (B, C, H, W):
        raise ShapeError(f"masks: expected shape (B, C, H, W) = {(B, C, H, W)} like frames, got {tuple(masks.shape)}")
    if shadow_mask is not None:
        if not isinstance(shadow_mask, torch.Tensor):
            raise TypeError(f"shadow_mask: expected a torch.Tensor, got {type(shadow_mask).__name__}")
        if shadow_mask.shape not in ((C, H, W), (B, C, H, W)):
            raise ShapeError(
                f"shadow_mask: expected shape (C, H, W) = {(C, H, W)} or (B, C, H, W) = {(B, C, H, W)}, "
                f"got {tuple(shadow_mask.shape)}"
            )
        sh_all = (shadow_mask if shadow_mask.dtype == torch.bool else shadow_mask != 0).detach().cpu().numpy()
    device = masks.device
    m_all = (masks if masks.dtype == torch.bool else masks != 0).detach().cpu().numpy()
    out = m_all.copy()
    _check_image(frames, "frames")
    _check_image(plates, "plates")
    if iterations == 0 or not m_all.any():
        return torch.from_numpy(out).to(device)
    for c in range(C):
        jobs, residuals = [], []
        for b in range(B):
            if not m_all[b, c].any():
                continue
            job = _prepare(_unit_numpy(frames[b, c]), _unit_numpy(plates[c] if plates.dim() == 4 else plates[b, c]),
                           m_all[b, c], confident_erosion, band, min_component_ratio)
            job["b"] = b
            jobs.append(job)
            residuals.append(job.pop("residuals"))
        if not jobs:
            continue
        mean, cov = _noise_model(np.concatenate(residuals))
        chol = np.linalg.cholesky(cov)
        changed = []
        for j in jobs:
            _background_zones(j, mean, chol, shadow_min_ratio)
            changed.append(j["f"][j["ring_changed"]])
        changed = np.concatenate(changed)
        bg_colours = None
        if background_colour_weight > 0 and changed.shape[0] >= 20:
            bg_colours = _fit_gmm(changed, components)
        for j in jobs:
            if shadow_mask is not None:
                r0, r1, c0, c1 = j["box"]
                j["shadow_zone"] |= (sh_all[c] if sh_all.ndim == 3 else sh_all[j["b"], c])[r0:r1, c0:c1]
            _unaries(j, mean, chol, shadow_min_ratio, shadow_weight, background_colour_weight, bg_colours)
            j["pairs"] = _potts_weights(j["f"], smoothness)
        samples = np.concatenate([j["f"][j["sure"]] for j in jobs])
        for _ in range(iterations):
            fg_colours = _fit_gmm(samples, components)
            for j in jobs:
                x = j["f"][j["free"]]
                cost_fg = np.zeros(j["free"].shape)
                cost_fg[j["free"]] = -np.logaddexp(math.log1p(-FOREGROUND_OUTLIER) + fg_colours.log_pdf(x),
                                                   math.log(FOREGROUND_OUTLIER))
                j["label"] = graph_cut(cost_fg, j["cost_bg"], j["fixed"], j["pairs"])
            samples = np.concatenate([j["f"][j["label"]] for j in jobs])
        for j in jobs:
            r0, r1, c0, c1 = j["box"]
            region = out[j["b"], c, r0:r1, c0:c1]
            region[j["near"]] = j["label"][j["near"]]
    return torch.from_numpy(out).to(device)


def _prepare(f: np.ndarray, p: np.ndarray, m: np.ndarray, confident_erosion: int, band: float,
             min_component_ratio: float) -> dict:
    """The regions of one image: the bounding box of the band, confident / free / fixed pixels,
    the ring of sure background and the noise residuals."""
    H, W = m.shape
    seed = _seed(m, min_component_ratio)
    ys, xs = np.nonzero(seed)
    (y0, y1), (x0, x1) = np.quantile(ys, [0.005, 0.995]), np.quantile(xs, [0.005, 0.995])
    band_px = max(1, int(round(band * (max(y1 - y0, x1 - x0) + 1))))
    ring_px = max(3, band_px // 3)
    pad = band_px + ring_px + 1
    r0, r1 = max(0, int(ys.min()) - pad), min(H, int(ys.max()) + pad + 1)
    c0, c1 = max(0, int(xs.min()) - pad), min(W, int(xs.max()) + pad + 1)
    s8 = seed[r0:r1, c0:c1].astype(np.uint8)
    # erosion leaves the image border alone (OpenCV's default border), so a subject cut by the
    # border keeps its confident pixels there
    sure = (cv2.erode(s8, _disc(confident_erosion)) > 0) if confident_erosion > 0 else s8 > 0
    if not sure.any():  # a thin mask: its own pixels are the only foreground samples
        sure = s8 > 0
    dist = cv2.distanceTransform((s8 == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # The band with the regions it encloses: a lost torso's middle may lie farther than band_px
    # from every mask pixel, behind gaps in the band (where the upper arms were). "Outside" is
    # what the box's border reaches through passages at least 2 gap_px wide; the ring of sure
    # background is the outside within ring_px of the band.
    gap_px = max(2, band_px // 4)
    outside = cv2.morphologyEx((dist > band_px).astype(np.uint8), cv2.MORPH_OPEN, _disc(gap_px))
    outside = _fill(1 - outside) == 0
    near = ~outside
    ring = outside & (dist <= band_px + ring_px)
    fixed = np.where(sure, 1, np.where(near, 0, 2)).astype(np.int8)
    fc = np.ascontiguousarray(f[:, r0:r1, c0:c1].transpose(1, 2, 0), dtype=np.float64)
    pc = np.ascontiguousarray(p[:, r0:r1, c0:c1].transpose(1, 2, 0), dtype=np.float64)
    # noise residuals: every pixel of the image away from the seed (the plate's background)
    away = cv2.dilate(seed.astype(np.uint8), _disc(confident_erosion + 1)) == 0
    stride = max(1, int(math.sqrt(away.sum() / 50000.0)))
    sel = away[::stride, ::stride]
    res = (f[:, ::stride, ::stride][:, sel] - p[:, ::stride, ::stride][:, sel]).T.astype(np.float64)
    return dict(box=(r0, r1, c0, c1), band_px=band_px, f=fc, p=pc, sure=sure, near=near, ring=ring,
                fixed=fixed, free=fixed == 0, residuals=res)


def _background_zones(job: dict, mean: np.ndarray, chol: np.ndarray, shadow_min_ratio: float) -> None:
    """Where the background near the subject is shadowed, or has changed since the plate.

    Every pixel of the band and of the ring of sure background around it is classified as a
    cast shadow (the shadow model explains it better than the plate by :data:`_EVIDENCE_NATS`,
    and better than the uniform density by as much) or as changed (neither the plate nor a
    shadow explains it better than the uniform density). An 8-connected region of shadowed
    (changed) pixels that reaches the ring continues beyond the subject's reach: it is the
    background's, and the background model gets its shadow (background-colour) component there
    (job["shadow_zone"], job["colour_zone"], grown by a few pixels for soft edges). The changed
    ring pixels (job["ring_changed"]) train the background-colour mixture.
    """
    ring, free = job["ring"], job["free"]
    open_ = ring | free
    lp, ls = _plate_log_pdfs(job["f"][open_], job["p"][open_], mean, chol, shadow_min_ratio)
    job["log_plate"] = np.zeros(open_.shape)
    job["log_shadow"] = np.zeros(open_.shape)
    job["log_plate"][open_], job["log_shadow"][open_] = lp, ls
    shadow = np.zeros(open_.shape, bool)
    changed = np.zeros(open_.shape, bool)
    shadow[open_] = (ls > lp + _EVIDENCE_NATS) & (ls > _EVIDENCE_NATS)
    changed[open_] = np.maximum(lp, ls) < 0.0
    changed &= ~shadow
    grow = _disc(max(1, job["band_px"] // 10))
    zones = []
    for flag in (shadow, changed):
        n, lab = cv2.connectedComponents(flag.astype(np.uint8), connectivity=8)
        hits = np.bincount(lab[ring & flag], minlength=n)
        reach = hits >= _EVIDENCE_PIXELS
        reach[0] = False
        zone = reach[lab]
        zones.append(cv2.dilate(zone.astype(np.uint8), grow) > 0 if zone.any() else zone)
    job["shadow_zone"], job["colour_zone"] = zones
    job["ring_changed"] = ring & changed


def _unaries(job: dict, mean: np.ndarray, chol: np.ndarray, shadow_min_ratio: float, shadow_weight: float,
             background_colour_weight: float, bg_colours: _GMM | None) -> None:
    """The background cost of the free pixels of one image (job["cost_bg"])."""
    free = job["free"]
    x = job["f"][free]
    log_plate, log_shadow = job["log_plate"][free], job["log_shadow"][free]
    shadow = job["shadow_zone"][free] & (shadow_weight > 0)
    colour = job["colour_zone"][free] & (bg_colours is not None)
    w_plate = 1.0 - np.where(shadow, shadow_weight, 0.0) - np.where(colour, background_colour_weight, 0.0)
    with np.errstate(divide="ignore"):
        log_bg = np.log(w_plate) + log_plate
        if shadow.any():
            log_bg = np.logaddexp(log_bg, np.where(shadow, math.log(shadow_weight), -np.inf) + log_shadow)
        if colour.any():
            log_bg = np.logaddexp(log_bg, np.where(colour, math.log(background_colour_weight), -np.inf)
                                  + bg_colours.log_pdf(x))
    log_bg = np.logaddexp(math.log1p(-BACKGROUND_OUTLIER) + log_bg, math.log(BACKGROUND_OUTLIER))
    cost = np.zeros(free.shape)
    cost[free] = -log_bg
    job["cost_bg"] = cost


def floor_mask(rig, radius: float = 3.0) -> torch.Tensor:
    """The pixels that see the floor near the capture area, for ``shadow_mask``.

    A pixel's ray (lens distortion removed) sees the floor when it meets the plane z = 0 in
    front of the camera within ``radius`` metres (horizontally) of the world origin (the
    project's world frame: Z up, metres, floor at z = 0). Walls and furniture are not known, so
    choose ``radius`` inside the room: a ray that meets the floor beyond it (over a torso,
    past the subject) is not the floor's.

    Args:
        rig: a :class:`torchmocap.cameras.CameraRig` whose cameras share one size (W, H).
        radius: metres around the origin.

    Returns:
        ``(C, H, W)`` bool on the CPU.
    """
    sizes = rig.sizes.cpu()
    if not bool((sizes == sizes[0]).all()):
        raise ShapeError(f"floor_mask: the cameras have different sizes {sizes.tolist()}; select cameras of one size")
    w, h = int(sizes[0, 0]), int(sizes[0, 1])
    rig = rig.to(device="cpu", dtype=torch.float64)
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    pix = torch.stack([uu, vv], -1).reshape(1, -1, 2).expand(len(rig), -1, -1)
    origin, d = rig.pixel_to_ray(pix)
    dz = d[..., 2]
    s = -origin[:, None, 2] / torch.where(dz < -1e-12, dz, torch.full_like(dz, -1e-12))
    hit = origin[:, None, :2] + s.unsqueeze(-1) * d[..., :2]
    ok = (dz < -1e-12) & (origin[:, None, 2] > 0) & (hit.norm(dim=-1) <= radius)
    return ok.reshape(len(rig), h, w)
