"""2.5D terrains: a regular height grid, bilinear heights and slopes, batched ray casting.

Frames and conventions (used by every simulator that imports this module):

- World frame: ``x`` forward along the scenario (the direction of the corridor / road),
  ``y`` to the left, ``z`` up; metres.
- ``Terrain.heights[i, j]`` is the ground height (m) at the grid **node**
  ``(origin[0] + i * resolution, origin[1] + j * resolution)``. Between nodes the ground is
  the bilinear interpolant, which reproduces planes exactly. Outside the grid the border
  heights are extended (the query point is clamped onto the grid).
- Features are as sharp as the resolution allows: a step (curb, post side) is a ramp one
  cell wide, so with the default 0.05 m cells a 0.12 m curb has a 67 deg face.

Everything numeric is jit-able, vmap-able (also over stacked terrains) and differentiable
with respect to the heights and the query points (bilinear interpolation is piecewise
smooth; gradients are those of the cell the point lies in).

Builders: :func:`flat`, :func:`corridor` (paper Fig. 14-17), :func:`curb_road`
(Fig. 18-19), :func:`rough`, :func:`posts_and_trees`, :func:`ditch`; combine them with
:func:`combine` (sum or max of heights on one grid). Ground truth for traversability:
:func:`obstacle_mask`.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

__all__ = [
    "Terrain",
    "flat",
    "corridor",
    "corridor_profile",
    "curb_road",
    "rough",
    "posts_and_trees",
    "ditch",
    "combine",
    "tilted",
    "height_at",
    "height_gradient",
    "ground_truth_slope",
    "raycast",
    "obstacle_mask",
    "node_coordinates",
]

Extent = tuple[float, float, float, float]


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Terrain(eqx.Module):
    """A 2.5D terrain: heights on a regular grid of nodes.

    Attributes:
        origin: ``(2,)`` world ``(x, y)`` of node ``[0, 0]`` (m).
        resolution: ``()`` node spacing (m), the same along x and y.
        heights: ``(nx, ny)`` ground height at each node (m); ``nx, ny >= 2``.

    Construct with ``Terrain(heights, origin, resolution)``; concrete inputs are checked
    (shapes, finite values, positive resolution) and raise ``ValueError`` naming the problem.
    """

    heights: Float[Array, "nx ny"]
    origin: Float[Array, "2"]
    resolution: Float[Array, ""]

    def __init__(self, heights, origin=(0.0, 0.0), resolution=0.05):
        heights = jnp.asarray(heights, dtype=float)
        origin = jnp.asarray(origin, dtype=float)
        resolution = jnp.asarray(resolution, dtype=float)
        if heights.ndim != 2 or heights.shape[0] < 2 or heights.shape[1] < 2:
            raise ValueError(
                f"Terrain heights must have shape (nx, ny) with nx, ny >= 2, got {heights.shape}")
        if origin.shape != (2,):
            raise ValueError(f"Terrain origin must have shape (2,), got {origin.shape}")
        if resolution.shape != ():
            raise ValueError(f"Terrain resolution must be a scalar, got shape {resolution.shape}")
        if _is_concrete(resolution) and not float(resolution) > 0:
            raise ValueError(f"Terrain resolution must be > 0 m, got {float(resolution)}")
        if _is_concrete(heights) and not np.isfinite(np.asarray(heights)).all():
            raise ValueError("Terrain heights contain NaN or inf")
        if _is_concrete(origin) and not np.isfinite(np.asarray(origin)).all():
            raise ValueError("Terrain origin contains NaN or inf")
        self.heights = heights
        self.origin = origin
        self.resolution = resolution

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.heights.shape[-2:])

    @property
    def extent(self) -> Extent:
        """``(x_min, x_max, y_min, y_max)`` of the node grid (m); needs concrete fields."""
        nx, ny = self.shape
        ox, oy = (float(v) for v in self.origin)
        r = float(self.resolution)
        return (ox, ox + (nx - 1) * r, oy, oy + (ny - 1) * r)


# --------------------------------------------------------------------------- queries


def height_at(terrain: Terrain, xy: Float[Array, "... 2"]) -> Float[Array, "..."]:
    """Bilinear ground height (m) at world points ``xy`` (``(..., 2)``, m).

    Points outside the grid get the height of the nearest border point.
    """
    xy = jnp.asarray(xy, dtype=float)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"height_at expects points of shape (..., 2), got {xy.shape}")
    h = terrain.heights
    nx, ny = h.shape
    u = jnp.clip((xy[..., 0] - terrain.origin[0]) / terrain.resolution, 0.0, nx - 1.0)
    v = jnp.clip((xy[..., 1] - terrain.origin[1]) / terrain.resolution, 0.0, ny - 1.0)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, nx - 2)
    j0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, ny - 2)
    fu = u - i0
    fv = v - j0
    h00 = h[i0, j0]
    h10 = h[i0 + 1, j0]
    h01 = h[i0, j0 + 1]
    h11 = h[i0 + 1, j0 + 1]
    return (1 - fu) * (1 - fv) * h00 + fu * (1 - fv) * h10 + (1 - fu) * fv * h01 + fu * fv * h11


def height_gradient(terrain: Terrain, xy: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """Gradient ``(dz/dx, dz/dy)`` (dimensionless) of the bilinear height at ``xy``.

    Inside a cell this is the exact derivative of the interpolant; on a cell border it is
    the derivative of the cell above/right of the border. Zero outside the grid along a
    clamped axis.
    """
    xy = jnp.asarray(xy, dtype=float)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"height_gradient expects points of shape (..., 2), got {xy.shape}")
    return _height_gradient_flat(terrain, xy.reshape(-1, 2)).reshape(xy.shape)


@jax.jit
def _height_gradient_flat(terrain, flat_xy):
    return jax.vmap(jax.grad(height_at, argnums=1), in_axes=(None, 0))(terrain, flat_xy)


def ground_truth_slope(terrain: Terrain, xy: Float[Array, "... 2"],
                       heading: Float[Array, "..."] | float = 0.0) -> Float[Array, "..."]:
    """Directional slope ``dz/ds`` (rise over run, = tan of the slope angle) along ``heading``.

    ``heading`` (rad) is measured from the world x axis towards y; positive slope is uphill
    in the driving direction.
    """
    g = height_gradient(terrain, xy)
    heading = jnp.asarray(heading, dtype=float)
    return g[..., 0] * jnp.cos(heading) + g[..., 1] * jnp.sin(heading)


def _raycast_one(terrain, origin, direction, max_range, n_steps, n_bisect, miss_value):
    d = direction / jnp.linalg.norm(direction)

    def gap(t):  # height of the ray point above the ground (m)
        p = origin + t * d
        return p[2] - height_at(terrain, p[:2])

    ts = jnp.linspace(0.0, 1.0, n_steps + 1) * max_range
    pts = origin[None, :] + ts[:, None] * d[None, :]
    f = pts[:, 2] - height_at(terrain, pts[:, :2])
    below = f <= 0.0
    any_hit = jnp.any(below)
    first = jnp.argmax(below)
    k = jnp.maximum(first, 1)
    ta, tb = ts[k - 1], ts[k]

    def bisect(_, ab):
        a, b = ab
        m = 0.5 * (a + b)
        hit = gap(m) <= 0.0
        return jnp.where(hit, a, m), jnp.where(hit, m, b)

    ta, tb = jax.lax.fori_loop(0, n_bisect, bisect, (ta, tb))
    # Final secant step on the bracket (exact on a plane). The bracket is held constant
    # for differentiation, which gives the implicit-function gradient dt = -df / f'(t).
    ta = jax.lax.stop_gradient(ta)
    tb = jax.lax.stop_gradient(tb)
    fa, fb = gap(ta), gap(tb)
    denom = fa - fb
    safe = denom > 0.0
    w = jnp.where(safe, fa / jnp.where(safe, denom, 1.0), 0.5)
    t = ta + jnp.clip(w, 0.0, 1.0) * (tb - ta)
    t = jnp.where(first == 0, 0.0, t)
    return jnp.where(any_hit, t, miss_value)


def raycast(terrain: Terrain, origins: Float[Array, "n 3"], directions: Float[Array, "n 3"],
            max_range: float, *, n_steps: int = 256, n_bisect: int = 24,
            miss_value: float = float("inf")) -> Float[Array, "n"]:
    """Range (m) along each ray to its first ground hit; ``miss_value`` (default ``inf``) if none.

    Args:
        terrain: the ground.
        origins: ``(n, 3)`` ray start points, world frame (m).
        directions: ``(n, 3)`` ray directions (any non-zero length; normalised here).
        max_range: rays are searched over ``[0, max_range]`` (m).
        n_steps: fixed number of march intervals (static); a feature thinner than
            ``max_range / n_steps`` along the ray can be missed.
        n_bisect: bisection iterations on the first bracketing interval (static), followed
            by one secant step (exact for a planar patch).
        miss_value: returned where the ray never meets the ground (use ``max_range`` to mimic
            a scanner's saturated reading). ``jnp.isfinite(r)`` is the hit mask by default.

    A ray starting below the ground returns 0. Differentiable with respect to the heights,
    origins and directions through the implicit function of the hit point.
    """
    origins = jnp.asarray(origins, dtype=float)
    directions = jnp.asarray(directions, dtype=float)
    if origins.ndim != 2 or origins.shape[-1] != 3:
        raise ValueError(f"raycast origins must have shape (n, 3), got {origins.shape}")
    if directions.shape != origins.shape:
        raise ValueError(
            f"raycast directions shape {directions.shape} != origins shape {origins.shape}")
    if n_steps < 1 or n_bisect < 0:
        raise ValueError(f"raycast needs n_steps >= 1 and n_bisect >= 0, got {n_steps}, {n_bisect}")
    max_range = jnp.asarray(max_range, dtype=float)
    miss = jnp.asarray(miss_value, dtype=float)
    return _raycast_batch(terrain, origins, directions, max_range, miss, n_steps, n_bisect)


@functools.partial(jax.jit, static_argnums=(5, 6))
def _raycast_batch(terrain, origins, directions, max_range, miss, n_steps, n_bisect):
    return jax.vmap(_raycast_one, in_axes=(None, 0, 0, None, None, None, None))(
        terrain, origins, directions, max_range, n_steps, n_bisect, miss)


@jax.jit
def obstacle_mask(terrain: Terrain, max_step: float = 0.08) -> Bool[Array, "nx ny"]:
    """Ground-truth obstacle nodes: the height step to any 8-neighbour exceeds ``max_step`` (m).

    A node is marked when it is on either side of the step (both the top and the foot of a
    curb); ``~obstacle_mask(t)`` is the traversable mask.
    """
    h = terrain.heights
    hp = jnp.pad(h, 1, mode="edge")
    nx, ny = h.shape
    step = jnp.zeros_like(h)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            nb = hp[1 + di:1 + di + nx, 1 + dj:1 + dj + ny]
            step = jnp.maximum(step, jnp.abs(nb - h))
    return step > max_step


def node_coordinates(terrain: Terrain) -> tuple[Float[Array, "nx"], Float[Array, "ny"]]:
    """World x (``(nx,)``) and y (``(ny,)``) coordinates of the grid nodes (m)."""
    nx, ny = terrain.heights.shape
    xs = terrain.origin[0] + terrain.resolution * jnp.arange(nx)
    ys = terrain.origin[1] + terrain.resolution * jnp.arange(ny)
    return xs, ys


# --------------------------------------------------------------------------- builders


def _grid(extent: Extent, resolution: float):
    x0, x1, y0, y1 = (float(e) for e in extent)
    resolution = float(resolution)
    if not resolution > 0:
        raise ValueError(f"resolution must be > 0 m, got {resolution}")
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"extent must be (x_min, x_max, y_min, y_max) with max > min, got {extent}")
    nx = int(round((x1 - x0) / resolution)) + 1
    ny = int(round((y1 - y0) / resolution)) + 1
    nx, ny = max(nx, 2), max(ny, 2)
    xs = x0 + resolution * jnp.arange(nx)
    ys = y0 + resolution * jnp.arange(ny)
    return xs, ys, (x0, y0)


def flat(extent: Extent = (-2.0, 38.0, -2.0, 2.0), resolution: float = 0.05,
         height: float = 0.0) -> Terrain:
    """A level plane at ``height`` (m) over ``extent = (x_min, x_max, y_min, y_max)`` (m)."""
    xs, ys, o = _grid(extent, resolution)
    return Terrain(jnp.full((xs.shape[0], ys.shape[0]), float(height)), o, resolution)


def corridor_profile(x: Float[Array, "..."], *, start: float = 6.0, up_length: float = 4.0,
                     up_slope_deg: float = 2.0, plateau_length: float = 6.0,
                     steep_length: float = 3.0, steep_slope_deg: float = 5.0,
                     blend: float = 0.3) -> Float[Array, "..."]:
    """Height (m) of the corridor of paper Fig. 14-17 at distance ``x`` (m) along it.

    Level floor, from ``start`` a small uphill (``up_slope_deg`` over ``up_length``), a
    plateau, a steeper uphill (``steep_slope_deg`` over ``steep_length``), then level
    again. Both slopes rise in +x (the paper does not say whether the second one rises or
    falls; we chose "rises", so the plateau is a landing). Each kink is rounded over
    ``blend`` metres (a smooth quadratic transition, so wheel heights are C1).
    """
    x = jnp.asarray(x, dtype=float)
    s1 = np.tan(np.deg2rad(up_slope_deg))
    s2 = np.tan(np.deg2rad(steep_slope_deg))
    knots = np.cumsum([start, up_length, plateau_length, steep_length])
    slopes_after = np.array([s1, 0.0, s2, 0.0])
    slopes_before = np.array([0.0, s1, 0.0, s2])

    def smooth_ramp(x, x0, b):  # integral of a linear blend of a unit step: C1 "hinge"
        if b <= 0:
            return jnp.maximum(x - x0, 0.0)
        t = jnp.clip((x - x0 + 0.5 * b) / b, 0.0, 1.0)
        inside = 0.5 * b * t * t
        return jnp.where(x - x0 > 0.5 * b, x - x0, inside)

    z = jnp.zeros_like(x)
    for x0, sa, sb in zip(knots, slopes_after, slopes_before):
        z = z + (sa - sb) * smooth_ramp(x, float(x0), float(blend))
    return z


def corridor(extent: Extent = (-2.0, 38.0, -1.5, 1.5), resolution: float = 0.05,
             **profile_kwargs) -> Terrain:
    """The paper's corridor (Fig. 14-17) as a terrain; heights from :func:`corridor_profile`.

    The profile varies only along x; the floor is level across (y).
    """
    xs, ys, o = _grid(extent, resolution)
    z = corridor_profile(xs, **profile_kwargs)
    return Terrain(jnp.broadcast_to(z[:, None], (xs.shape[0], ys.shape[0])), o, resolution)


def _gaussian_field(key, shape, resolution, sigma, correlation_length):
    """Stationary Gaussian random field, std ``sigma``, Gaussian correlation of length ``ell``."""
    noise = jax.random.normal(key, shape)
    kx = jnp.fft.fftfreq(shape[0], d=resolution) * 2 * jnp.pi
    ky = jnp.fft.fftfreq(shape[1], d=resolution) * 2 * jnp.pi
    k2 = kx[:, None] ** 2 + ky[None, :] ** 2
    filt = jnp.exp(-0.25 * k2 * correlation_length ** 2)
    field = jnp.real(jnp.fft.ifft2(jnp.fft.fft2(noise) * filt))
    field = field - jnp.mean(field)
    return sigma * field / jnp.maximum(jnp.std(field), 1e-300)


def rough(key: Array, extent: Extent = (-2.0, 38.0, -2.0, 2.0), resolution: float = 0.05,
          sigma: float = 0.03, correlation_length: float = 0.3) -> Terrain:
    """Rough ground: a zero-mean Gaussian random field of height.

    Args:
        key: ``jax.random`` key.
        sigma: standard deviation of the height over the grid (m), exactly (normalised).
        correlation_length: length scale of the Gaussian filter applied to white noise (m).
    The field is periodic over the extent (FFT filtering).
    """
    if sigma < 0 or correlation_length <= 0:
        raise ValueError(f"rough needs sigma >= 0 and correlation_length > 0, "
                         f"got {sigma}, {correlation_length}")
    xs, ys, o = _grid(extent, resolution)
    z = _gaussian_field(key, (xs.shape[0], ys.shape[0]), float(resolution), float(sigma),
                        float(correlation_length))
    return Terrain(z, o, resolution)


def curb_road(key: Array, extent: Extent = (-2.0, 38.0, -5.0, 5.0), resolution: float = 0.05,
              curb_y: float = 2.0, curb_height: float = 0.12, gravel_y: float = -2.5,
              gravel_sigma: float = 0.01, gravel_correlation: float = 0.1) -> Terrain:
    """A road with a sidewalk curb on the left and gravel on the right (paper Fig. 18-19).

    The asphalt (``gravel_y < y < curb_y``) is level at 0; the sidewalk (``y >= curb_y``) is
    ``curb_height`` (m) higher, with a one-cell step; beyond ``y <= gravel_y`` the ground is
    gravel: a random field of std ``gravel_sigma`` (m) and correlation ``gravel_correlation``.
    """
    xs, ys, o = _grid(extent, resolution)
    nx, ny = xs.shape[0], ys.shape[0]
    side = jnp.where(ys >= curb_y, curb_height, 0.0)
    z = jnp.broadcast_to(side[None, :], (nx, ny))
    gravel = _gaussian_field(key, (nx, ny), float(resolution), float(gravel_sigma),
                             float(gravel_correlation))
    z = z + jnp.where((ys <= gravel_y)[None, :], gravel, 0.0)
    return Terrain(z, o, resolution)


def posts_and_trees(centers: Float[Array, "k 2"], radii: Float[Array, "k"],
                    heights: Float[Array, "k"], extent: Extent = (-2.0, 38.0, -5.0, 5.0),
                    resolution: float = 0.05) -> Terrain:
    """Vertical cylinders (posts, tree trunks) on level ground at 0, rasterised as tall nodes.

    A node whose position lies within ``radii[k]`` of ``centers[k]`` (m) gets height
    ``heights[k]`` (m; the tallest if several overlap); every cylinder covers at least the
    node nearest its centre, so thin posts are never lost. Add to other ground with
    :func:`combine`.
    """
    centers = jnp.asarray(centers, dtype=float).reshape(-1, 2)
    radii = jnp.asarray(radii, dtype=float).reshape(-1)
    heights = jnp.asarray(heights, dtype=float).reshape(-1)
    if not (centers.shape[0] == radii.shape[0] == heights.shape[0]):
        raise ValueError(f"posts_and_trees: {centers.shape[0]} centers, {radii.shape[0]} radii, "
                         f"{heights.shape[0]} heights: lengths must match")
    if bool(jnp.any(radii < 0)):
        raise ValueError("posts_and_trees: radii must be >= 0")
    xs, ys, o = _grid(extent, resolution)
    px = xs[:, None, None]
    py = ys[None, :, None]
    d2 = (px - centers[None, None, :, 0]) ** 2 + (py - centers[None, None, :, 1]) ** 2
    r_eff = jnp.maximum(radii, 0.5 * float(resolution) * np.sqrt(2.0) + 1e-9)
    inside = d2 <= r_eff[None, None, :] ** 2
    z = jnp.max(jnp.where(inside, heights[None, None, :], 0.0), axis=-1, initial=0.0)
    return Terrain(z, o, resolution)


def ditch(start: Float[Array, "2"], end: Float[Array, "2"], width: float = 0.6,
          depth: float = 0.3, bottom_width: float = 0.2,
          extent: Extent = (-2.0, 38.0, -5.0, 5.0), resolution: float = 0.05) -> Terrain:
    """A straight trapezoidal ditch from ``start`` to ``end`` (world xy, m) in level ground.

    Depth ``depth`` (m) over ``bottom_width`` around the centre line, rising linearly to 0
    at ``width / 2`` from it (m). Ends are rounded (distance to the segment).
    """
    if not (width > bottom_width >= 0 and depth >= 0):
        raise ValueError(f"ditch needs width > bottom_width >= 0 and depth >= 0, "
                         f"got {width}, {bottom_width}, {depth}")
    a = jnp.asarray(start, dtype=float)
    b = jnp.asarray(end, dtype=float)
    xs, ys, o = _grid(extent, resolution)
    p = jnp.stack(jnp.meshgrid(xs, ys, indexing="ij"), axis=-1)
    ab = (b - a)[None, None, :]
    rel = p - a[None, None, :]
    t = jnp.clip(jnp.sum(rel * ab, axis=-1) / jnp.maximum(jnp.sum(ab * ab), 1e-12), 0.0, 1.0)
    d = jnp.linalg.norm(rel - t[..., None] * ab, axis=-1)
    frac = jnp.clip((0.5 * width - d) / (0.5 * (width - bottom_width)), 0.0, 1.0)
    return Terrain(-depth * frac, o, resolution)


def combine(*terrains: Terrain, op: str = "sum") -> Terrain:
    """Combine terrains on the same grid: ``op="sum"`` adds heights, ``"max"`` takes the max.

    Typical use: ``combine(corridor(), rough(key, sigma=0.005), posts_and_trees(...))``.
    """
    if not terrains:
        raise ValueError("combine needs at least one terrain")
    ref = terrains[0]
    for k, t in enumerate(terrains[1:], start=1):
        if t.heights.shape != ref.heights.shape:
            raise ValueError(f"combine: terrain {k} has grid shape {t.heights.shape}, "
                             f"terrain 0 has {ref.heights.shape}; build them on one extent")
        if _is_concrete(t.origin) and not (np.allclose(np.asarray(t.origin), np.asarray(ref.origin))
                                           and np.isclose(float(t.resolution), float(ref.resolution))):
            raise ValueError(f"combine: terrain {k} has a different origin or resolution")
    hs = jnp.stack([t.heights for t in terrains])
    if op == "sum":
        h = jnp.sum(hs, axis=0)
    elif op == "max":
        h = jnp.max(hs, axis=0)
    else:
        raise ValueError(f"combine: unknown op {op!r}; use 'sum' or 'max'")
    return Terrain(h, ref.origin, ref.resolution)


def tilted(terrain: Terrain, angle, pivot_x: float = 0.0) -> Terrain:
    """``terrain`` on a plane tilted by ``angle`` (rad) about the line ``x = pivot_x``:
    heights ``- tan(angle) (x - pivot_x)``, so a positive angle runs downhill along +x (the
    vertical filter's pitch sign, nose down). jit-, vmap- and grad-able in ``angle``; e.g. a
    Monte Carlo start drawn from the filter's prior of the wheel-line pitch, where the world
    is otherwise level at the start (``jaxsam vertical --start-tilt``)."""
    xs, _ = node_coordinates(terrain)
    heights = terrain.heights - jnp.tan(angle) * (xs - pivot_x)[:, None]
    return Terrain(heights, terrain.origin, terrain.resolution)
