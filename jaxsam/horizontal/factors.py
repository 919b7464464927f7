"""Factors: declared once by decorating a residual, grouped by kind, batched as one pytree.

A factor kind is an *error function* written for one factor, ``e = fn(x_1, ..., x_s, z)``
(one argument per variable slot, then the factor's measurement ``z``), zero at a perfect
fit, declared with :func:`factor`, which names the slots' variable types and the error
dimension::

    @factor(Pose2, dim=2, name="gps")
    def gps(x, z):                     # x: (3,) pose, z: (2,) measured position (m)
        return x[:2] - z

    g = gps([0, 5], measurement=z, sigmas=[0.5, 0.5])   # a FactorGroup of two factors

All factors of one kind form a :class:`FactorGroup`; the error is vmapped over the group
and its Jacobians are one vmapped ``jacfwd`` (in each slot's tangent, through the variable
type's retraction). The whitened residual is ``weight * W e`` with ``W`` the
upper-triangular square-root information (``W^T W = Sigma^-1``). The stacked whitened
residuals of all groups make ``r(theta)`` of paper eq. 1-3, with unit covariance. A new kind
works with every linear solver, ``vmap`` batches, marginals, gradients and robust kernels
with no other edit.

Built-in kinds (declared the same way, below):

==================  =========================  ====  ==========================================
kind                variables (slots)          dim   error ``e`` (zero at a perfect fit)
==================  =========================  ====  ==========================================
``between``         pose i, pose j             3     g2o EDGE_SE2 ``t2v(z^-1 (x_i^-1 x_j))``;
                                                     motion factors (eq. 4-7) are of this kind
``prior``           pose                       3     g2o EDGE_PRIOR_SE2 ``t2v(z^-1 x)``
``point``           pose, point                2     eq. 13 ``h(x, l) - z`` (EDGE_SE2_XY)
``anchored_point``  pose, anchor, point        2     eq. 13 through the pose's anchor, point in
                                                     the common frame
``rendezvous``      pose a, anchor a,          2     eq. 13 with vehicle b's centre as feature
                    pose b, anchor b
``point_prior``     point                      2     ``l - z``
==================  =========================  ====  ==========================================

Anchors are pose variables like any other (usually the last ones of the problem).
``weight`` (0 or 1 per factor) masks factors without changing the structure, so problems of
one structure with different active sets (data up to time k) share one compile.

``robust`` (optional, any kind): a robust kernel (:mod:`jaxsam.association.robust`:
``Huber``, ``Cauchy``, ...) applied in the whitening. ``whitened`` returns
``sqrt(rho(s)/s) W e`` with ``s = ||W e||^2`` (so the summed squares are the robust cost
``sum rho(s)``) and ``linearize`` the iteratively reweighted ``sqrt(rho'(s)) (W e, W J)``
(GTSAM's robust noise model). ``None`` (default) is the quadratic cost, unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import between
from . import observation as obs
from .motion import motion_edge
from .noise import sqrt_information_from_covariance, sqrt_information_from_information
from .variables import Point2, Pose2, VariableType, as_values

__all__ = [
    "FactorKind", "factor", "factor_kind", "FactorGroup", "between_factors", "prior_factors",
    "motion_factors", "point_factors", "range_bearing_factors", "anchored_range_bearing_factors",
    "rendezvous_factors", "point_prior_factors", "POSE", "POINT",
]

POSE = Pose2.name
POINT = Point2.name


# --- declaring a factor kind ---------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class FactorKind:
    """A declared factor kind (see :func:`factor`); calling it builds a :class:`FactorGroup`.

    Attributes:
        name: unique name (a group's ``kind``).
        fn: the error ``fn(*slot_values, z) -> (dim,)``.
        variables: the slots' variable types.
        dim: error dimension.
        g2o: the g2o tag this kind is written as (``None``: not expressible in g2o).
    """

    name: str
    fn: Callable
    variables: tuple
    dim: int
    g2o: str | None = None

    @property
    def slots(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.variables)

    @property
    def arity(self) -> int:
        return len(self.variables)

    def error(self, *args):
        """``fn(*args)`` as a ``(dim,)`` vector (a scalar error of a ``dim=1`` kind is fine)."""
        e = jnp.reshape(self.fn(*args), (-1,))
        if e.shape != (self.dim,):
            raise ValueError(f"factor kind {self.name!r}: the error has {e.shape[0]} entries, "
                             f"declared dim={self.dim}")
        return e

    def __call__(self, *indices, measurement=None, sqrt_info=None, information=None, covariance=None,
                 sigmas=None, weight=None, robust=None) -> "FactorGroup":
        """``k`` factors of this kind: ``indices`` one ``(k,)`` int array per slot (ids of that
        slot's variable type), ``measurement`` ``(k, ...)`` (``None``: no measurement), and
        the noise as one of ``sqrt_info`` / ``information`` / ``covariance`` ``(k, d, d)`` or
        ``(d, d)``, or ``sigmas`` ``(d,)`` / ``(k, d)`` standard deviations (default: unit)."""
        name = f"{self.name} factors"
        if len(indices) != self.arity:
            raise ValueError(f"{name}: expected {self.arity} index arrays ({', '.join(self.slots)}), "
                             f"got {len(indices)}")
        first = indices[0] if indices else ()
        k = int(np.shape(first)[0]) if np.ndim(first) else 0
        if measurement is None:
            z = jnp.zeros((k, 0))
        else:
            z = jnp.asarray(measurement, dtype=jnp.float64) if _is_concrete(measurement) else measurement
            if z.ndim == 1:
                z = z[:, None]
            z = _check_array(f"{name} measurement", z, tuple(z.shape[1:]))
            k = z.shape[0]
        idx = tuple(_as_index(f"{name} {s}", i, k) for s, i in zip(self.slots, indices))
        if sigmas is not None:
            if any(v is not None for v in (sqrt_info, information, covariance)):
                raise ValueError(f"{name}: give only one of sigmas, sqrt_info, information, covariance")
            _check_positive(f"{name} sigmas", sigmas)
            s = jnp.broadcast_to(jnp.asarray(sigmas, dtype=jnp.float64), (k, self.dim))
            W = jax.vmap(jnp.diag)(1.0 / s)
        else:
            W = _sqrt_info(name, k, self.dim, sqrt_info, information, covariance)
        return _group(self, name, idx, z, W, weight, robust)


KINDS: dict[str, FactorKind] = {}


def factor(*variables, dim: int, name: str | None = None, g2o: str | None = None):
    """Decorator declaring a factor kind from its error function (see the module docstring).

    Args:
        variables: the variable type of each slot (:class:`~jaxsam.horizontal.variables.Pose2`,
            ``Point2``, a :class:`~jaxsam.horizontal.variables.Vector` subclass, ...).
        dim: the error dimension.
        name: the kind's name (default: the function's name); declaring a name again
            replaces the registry entry (groups built before keep their own kind).
        g2o: the g2o tag, if the kind can be written to a g2o file.

    Returns:
        the :class:`FactorKind`, callable as ``kind(*indices, measurement=..., sigmas=...)``.
    """
    for t in variables:
        if not (isinstance(t, type) and issubclass(t, VariableType)):
            raise TypeError(f"factor: slot types must be variable types (Pose2, Point2, a Vector "
                            f"subclass), got {t!r}")
    if not variables:
        raise TypeError("factor: a factor needs at least one variable slot")
    if not isinstance(dim, int) or dim < 1:
        raise TypeError(f"factor: dim must be an int >= 1, got {dim!r}")

    def deco(fn):
        kind = FactorKind(name or fn.__name__, fn, tuple(variables), int(dim), g2o)
        KINDS[kind.name] = kind
        return kind

    return deco


def factor_kind(kind) -> FactorKind:
    """The :class:`FactorKind` of ``kind`` (a kind or a registered name)."""
    if isinstance(kind, FactorKind):
        return kind
    try:
        return KINDS[kind]
    except (KeyError, TypeError):
        raise ValueError(f"unknown factor kind {kind!r}: declare it with @jaxsam.horizontal.factor "
                         f"(registered: {', '.join(sorted(KINDS))})") from None


# --- the built-in kinds ----------------------------------------------------------------

@factor(Pose2, Pose2, dim=3, name="between", g2o="EDGE_SE2")
def between_error(xi, xj, z):
    """g2o EDGE_SE2: ``t2v(z^-1 (x_i^-1 x_j))``, angle wrapped."""
    return between(z, between(xi, xj))


@factor(Pose2, dim=3, name="prior", g2o="EDGE_PRIOR_SE2")
def prior_error(x, z):
    """g2o EDGE_PRIOR_SE2: ``t2v(z^-1 x)``."""
    return between(z, x)


@factor(Pose2, Point2, dim=2, name="point", g2o="EDGE_SE2_XY")
def point_error(x, l, z):
    """Eq. 13: ``h(x, l) - z``, the point in the pose's frame."""
    return obs.observe_point(x, l) - z


@factor(Pose2, Pose2, Point2, dim=2, name="anchored_point")
def anchored_point_error(x, a, l, z):
    """Eq. 13 through the pose's anchor ``a``, point in the common frame."""
    return obs.observe_anchored_point(x, a, l) - z


@factor(Pose2, Pose2, Pose2, Pose2, dim=2, name="rendezvous")
def rendezvous_error(xa, aa, xb, ab, z):
    """Rendezvous: vehicle b's centre seen from vehicle a (eq. 13)."""
    return obs.observe_rendezvous(xa, aa, xb, ab) - z


@factor(Point2, dim=2, name="point_prior")
def point_prior_error(l, z):
    """``l - z``."""
    return l - z


class FactorGroup(eqx.Module):
    """All factors of one kind.

    Attributes:
        kind: the kind's name (static); ``spec`` is its :class:`FactorKind`.
        indices: one int array ``(k,)`` per slot, ids into that slot's variable type.
        measurement: ``(k, m)`` measurements ``z``.
        sqrt_info: ``(k, d, d)`` upper-triangular square-root information ``W``.
        weight: ``(k,)`` factor weights (1 active, 0 masked).
        robust: optional robust kernel (an ``eqx.Module`` with ``rho(s)`` and
            ``weight(s) = rho'(s)`` of the squared whitened norm ``s``, static threshold);
            ``None``: quadratic.
    """

    kind: str = eqx.field(static=True)
    spec: FactorKind = eqx.field(static=True)
    indices: tuple
    measurement: jax.Array
    sqrt_info: jax.Array
    weight: jax.Array
    robust: object = None

    def __init__(self, kind, indices, measurement, sqrt_info, weight, robust=None):
        spec = factor_kind(kind)
        self.kind, self.spec = spec.name, spec
        self.indices = tuple(indices)
        self.measurement, self.sqrt_info, self.weight, self.robust = measurement, sqrt_info, weight, robust

    @property
    def slots(self) -> tuple[str, ...]:
        return self.spec.slots

    @property
    def variable_types(self) -> tuple:
        return self.spec.variables

    @property
    def dim(self) -> int:
        return self.spec.dim

    @property
    def size(self) -> int:
        return self.weight.shape[-1]

    @property
    def is_prior(self) -> bool:
        """A factor on a single variable (counts as a prior for the gauge)."""
        return self.spec.arity == 1

    def _args(self, values):
        return [values[t][idx] for t, idx in zip(self.variable_types, self.indices)]

    def errors(self, values, points=None):
        """Unwhitened errors ``(k, d)`` at ``values`` (:class:`~jaxsam.horizontal.problem.Values`;
        ``errors(poses, points)`` also works)."""
        values = as_values(values, points)
        return jax.vmap(self.spec.error)(*self._args(values), self.measurement)

    def whitened(self, values, points=None):
        """Whitened residuals ``(k, d)``: ``weight * W e`` (robust-scaled)."""
        e = self.errors(values, points)
        r = jnp.einsum("kij,kj->ki", self.sqrt_info, e)
        if self.robust is not None:
            r = self.robust.scale(jnp.sum(r * r, axis=-1))[:, None] * r
        return self.weight[:, None] * r

    def linearize(self, values, points=None):
        """Whitened residuals ``(k, d)`` and Jacobian blocks, one ``(k, d, dim(slot))`` per slot,
        with respect to each slot's tangent at zero (through its retraction)."""
        values = as_values(values, points)
        types, fn = self.variable_types, self.spec.error
        nslot = len(types)

        def one(*a):
            xs, z = a[:nslot], a[nslot]

            def local(*d):
                return fn(*(t.retract(x, di) for t, x, di in zip(types, xs, d)), z)

            zeros = tuple(jnp.zeros((t.dim,), x.dtype) for t, x in zip(types, xs))
            return fn(*xs, z), jax.jacfwd(local, argnums=tuple(range(nslot)))(*zeros)

        e, jacs = jax.vmap(one)(*self._args(values), self.measurement)
        w = self.weight[:, None, None] * self.sqrt_info
        if self.robust is not None:
            rw = jnp.einsum("kij,kj->ki", self.sqrt_info, e)
            w = jnp.sqrt(self.robust.weight(jnp.sum(rw * rw, axis=-1)))[:, None, None] * w
        r = jnp.einsum("kij,kj->ki", w, e)
        J = tuple(jnp.einsum("kij,kjl->kil", w, Jb) for Jb in jacs)
        return r, J

    def objective(self):
        """``phi(d (D,), x (D,), z, W, w) = 0.5 ||r||^2`` of one factor, ``d`` the concatenated
        slot tangents at ``x`` (for exact Hessians: :func:`jaxsam.horizontal.adjoint.exact_hessian`)."""
        types, fn, robust = self.variable_types, self.spec.error, self.robust
        sizes = [t.dim for t in types]
        offs = [sum(sizes[:i]) for i in range(len(sizes))]

        def phi(d, x, z, W, w):
            e = fn(*(t.retract(x[o:o + s], d[o:o + s]) for t, o, s in zip(types, offs, sizes)), z)
            r = W @ e
            if robust is not None:
                r = robust.scale(jnp.sum(r * r)) * r
            r = w * r
            return 0.5 * jnp.sum(r * r)

        return phi


# --- constructors (validate concrete inputs; trace-safe for tuning) -------------------

def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _as_index(name, idx, k=None):
    if not _is_concrete(idx):
        return jnp.asarray(idx)
    a = np.asarray(idx)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D index array, got shape {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.equal(np.mod(a, 1), 0)):
            raise ValueError(f"{name}: indices must be integers, got {a.dtype}")
    if k is not None and a.shape[0] != k:
        raise ValueError(f"{name}: expected {k} indices, got {a.shape[0]}")
    if a.size and a.min() < 0:
        raise ValueError(f"{name}: negative index {int(a.min())}")
    return jnp.asarray(a.astype(np.int32))


def _check_array(name, x, shape_tail):
    x = jnp.asarray(x, dtype=jnp.float64) if _is_concrete(x) else x
    if x.ndim != len(shape_tail) + 1 or tuple(x.shape[1:]) != tuple(shape_tail):
        raise ValueError(f"{name}: expected shape (k, {', '.join(map(str, shape_tail))}), "
                         f"got {tuple(x.shape)}")
    if _is_concrete(x) and not bool(jnp.all(jnp.isfinite(x))):
        bad = int(np.argwhere(~np.isfinite(np.asarray(x)).reshape(x.shape[0], -1).all(1))[0, 0])
        raise ValueError(f"{name}: non-finite value (NaN or inf) in row {bad}")
    return x


def _check_positive(name, s):
    if _is_concrete(s):
        a = np.asarray(s)
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"{name}: standard deviations must be finite and > 0, got {a}")
    return s


def _sqrt_info(name, k, d, sqrt_info=None, information=None, covariance=None):
    given = [v is not None for v in (sqrt_info, information, covariance)]
    if sum(given) > 1:
        raise ValueError(f"{name}: give only one of sqrt_info, information, covariance")
    if not any(given):
        return jnp.broadcast_to(jnp.eye(d), (k, d, d))
    m = sqrt_info if sqrt_info is not None else (information if information is not None else covariance)
    m = jnp.asarray(m, dtype=jnp.float64) if _is_concrete(m) else m
    if m.shape == (d, d):
        m = jnp.broadcast_to(m, (k, d, d))
    if tuple(m.shape) != (k, d, d):
        raise ValueError(f"{name}: expected ({k}, {d}, {d}) or ({d}, {d}) matrices, got {tuple(m.shape)}")
    if sqrt_info is not None:
        return m
    if _is_concrete(m):
        mm = np.asarray(m)
        if not np.all(np.isfinite(mm)):
            raise ValueError(f"{name}: non-finite entries in the {'information' if information is not None else 'covariance'}")
        sym = 0.5 * (mm + np.swapaxes(mm, -1, -2))
        ev = np.linalg.eigvalsh(sym)
        if np.any(ev <= 0):
            bad = int(np.argwhere(ev.min(-1) <= 0)[0, 0])
            what = "information" if information is not None else "covariance"
            raise ValueError(f"{name}: {what} matrix {bad} is not positive definite "
                             f"(smallest eigenvalue {ev[bad].min():.3g})")
    if information is not None:
        return sqrt_information_from_information(m)
    return sqrt_information_from_covariance(m)


_motion_edges = jax.jit(jax.vmap(motion_edge))


@jax.jit
def _range_bearing_edges(r, b, sigma_r, sigma_beta):
    z = obs.cartesian_observation(r, b)
    W = sqrt_information_from_covariance(obs.observation_covariance(r, b, sigma_r, sigma_beta))
    return z, W


def _group(kind, name, indices, z, W, weight=None, robust=None):
    k = z.shape[0]
    if W.shape[-3:] != (k, factor_kind(kind).dim, factor_kind(kind).dim):
        raise ValueError(f"{name}: expected ({k}, {factor_kind(kind).dim}, {factor_kind(kind).dim}) "
                         f"square-root informations, got {tuple(W.shape)}")
    w = jnp.ones((k,)) if weight is None else jnp.asarray(weight, dtype=jnp.float64)
    if w.shape != (k,):
        raise ValueError(f"{name}: weight must have shape ({k},), got {w.shape}")
    if robust is not None and not (callable(getattr(robust, "rho", None)) and
                                   callable(getattr(robust, "weight", None)) and
                                   callable(getattr(robust, "scale", None))):
        raise ValueError(f"{name}: robust must be a kernel with rho, weight and scale methods "
                         f"(e.g. jaxsam.association.Huber(1.345)), got {type(robust).__name__}")
    return FactorGroup(kind=kind, indices=tuple(indices), measurement=z, sqrt_info=W, weight=w,
                       robust=robust)


def between_factors(i, j, z, *, sqrt_info=None, information=None, covariance=None, weight=None, robust=None):
    """Relative-pose factors (g2o EDGE_SE2): ``z`` ``(k, 3)`` is pose ``j`` in the frame of ``i``."""
    z = _check_array("between_factors z", z, (3,))
    k = z.shape[0]
    idx = (_as_index("between_factors i", i, k), _as_index("between_factors j", j, k))
    W = _sqrt_info("between_factors", k, 3, sqrt_info, information, covariance)
    return _group("between", "between_factors", idx, z, W, weight, robust)


def prior_factors(i, z, *, sqrt_info=None, information=None, covariance=None, weight=None, robust=None):
    """Pose priors (g2o EDGE_PRIOR_SE2) ``z`` ``(k, 3)``."""
    z = _check_array("prior_factors z", z, (3,))
    k = z.shape[0]
    W = _sqrt_info("prior_factors", k, 3, sqrt_info, information, covariance)
    return _group("prior", "prior_factors", (_as_index("prior_factors i", i, k),), z, W, weight, robust)


def motion_factors(i, j, controls, dt, sigmas, *, weight=None, robust=None):
    """Constant-turn motion factors (eq. 4-7) from pose ``i`` to pose ``j``.

    Args:
        controls: ``(k, 3)`` measured ``[v, vlat, omega]`` (m/s, m/s, rad/s); ``vlat`` is
            normally 0.
        dt: scalar or ``(k,)`` durations (s).
        sigmas: ``(3,)`` or ``(k, 3)`` ``[sigma_v, sigma_vlat, sigma_omega]`` (m/s, m/s, rad/s).
    """
    controls = _check_array("motion_factors controls", controls, (3,))
    k = controls.shape[0]
    sig = _check_positive("motion_factors sigmas", sigmas)
    sig = jnp.broadcast_to(jnp.asarray(sig, dtype=jnp.float64), (k, 3))
    dtv = jnp.broadcast_to(jnp.asarray(dt, dtype=jnp.float64), (k,))
    _check_positive("motion_factors dt", dt)
    z, W = _motion_edges(controls, dtv, sig)
    idx = (_as_index("motion_factors i", i, k), _as_index("motion_factors j", j, k))
    return _group("between", "motion_factors", idx, z, W, weight, robust)


def point_factors(pose, point, z, *, sqrt_info=None, information=None, covariance=None, weight=None, robust=None):
    """Cartesian observations (eq. 13, g2o EDGE_SE2_XY): ``z`` ``(k, 2)`` in the body frame."""
    z = _check_array("point_factors z", z, (2,))
    k = z.shape[0]
    W = _sqrt_info("point_factors", k, 2, sqrt_info, information, covariance)
    idx = (_as_index("point_factors pose", pose, k), _as_index("point_factors point", point, k))
    return _group("point", "point_factors", idx, z, W, weight, robust)


def _range_bearing_zw(name, ranges, bearings, sigma_r, sigma_beta):
    r = _check_array(f"{name} ranges", jnp.asarray(ranges)[:, None], (1,))[:, 0]
    b = _check_array(f"{name} bearings", jnp.asarray(bearings)[:, None], (1,))[:, 0]
    if r.shape != b.shape:
        raise ValueError(f"{name}: ranges {r.shape} and bearings {b.shape} differ in length")
    if _is_concrete(r) and bool(jnp.any(r < 0)):
        raise ValueError(f"{name}: negative range")
    _check_positive(f"{name} sigma_r", sigma_r)
    _check_positive(f"{name} sigma_beta", sigma_beta)
    return _range_bearing_edges(r, b, jnp.asarray(sigma_r, dtype=jnp.float64),
                                jnp.asarray(sigma_beta, dtype=jnp.float64))


def range_bearing_factors(pose, point, ranges, bearings, sigma_r, sigma_beta, *, weight=None, robust=None):
    """Range-bearing measurements turned Cartesian (eq. 9, 11), same-frame pose and point."""
    z, W = _range_bearing_zw("range_bearing_factors", ranges, bearings, sigma_r, sigma_beta)
    k = z.shape[0]
    idx = (_as_index("range_bearing_factors pose", pose, k),
           _as_index("range_bearing_factors point", point, k))
    return _group("point", "range_bearing_factors", idx, z, W, weight, robust)


def anchored_range_bearing_factors(pose, anchor, point, ranges, bearings, sigma_r, sigma_beta,
                                   *, weight=None, robust=None):
    """Range-bearing to a common-frame point from a pose in a vehicle frame with ``anchor``."""
    z, W = _range_bearing_zw("anchored_range_bearing_factors", ranges, bearings, sigma_r, sigma_beta)
    k = z.shape[0]
    n = "anchored_range_bearing_factors"
    idx = (_as_index(f"{n} pose", pose, k), _as_index(f"{n} anchor", anchor, k),
           _as_index(f"{n} point", point, k))
    return _group("anchored_point", n, idx, z, W, weight, robust)


def rendezvous_factors(pose_a, anchor_a, pose_b, anchor_b, ranges, bearings, sigma_r, sigma_beta,
                       *, weight=None, robust=None):
    """Rendezvous: vehicle a at ``pose_a`` measures range/bearing to vehicle b's centre."""
    z, W = _range_bearing_zw("rendezvous_factors", ranges, bearings, sigma_r, sigma_beta)
    k = z.shape[0]
    n = "rendezvous_factors"
    idx = tuple(_as_index(f"{n} {nm}", v, k) for nm, v in
                (("pose_a", pose_a), ("anchor_a", anchor_a), ("pose_b", pose_b), ("anchor_b", anchor_b)))
    return _group("rendezvous", n, idx, z, W, weight, robust)


def point_prior_factors(point, z, *, sqrt_info=None, information=None, covariance=None, weight=None, robust=None):
    """Priors on points ``z`` ``(k, 2)``."""
    z = _check_array("point_prior_factors z", z, (2,))
    k = z.shape[0]
    W = _sqrt_info("point_prior_factors", k, 2, sqrt_info, information, covariance)
    return _group("point_prior", "point_prior_factors", (_as_index("point_prior_factors point", point, k),),
                  z, W, weight, robust)
