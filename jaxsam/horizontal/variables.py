"""Variable types: what a factor's slot holds, its tangent dimension and its retraction.

A variable type is a class (never instantiated) with

- ``name``: a short unique name (``"pose"``, ``"point"``, or your own), used in messages,
  in :class:`~jaxsam.horizontal.problem.Values` and in a factor group's ``slots``;
- ``dim``: the tangent dimension, which is also the stored size (all types here are stored
  as their ``dim`` coordinates);
- ``retract(x, delta)``: ``x (k, dim)`` moved by the tangent step ``delta (k, dim)``;
- ``body_jacobian(x)``: ``(k, dim, dim)`` matrices ``T`` with ``delta_world = T delta_body``,
  the map from the body-frame tangent (GTSAM's convention) to the solver's tangent; the
  identity for Euclidean types.

Built in: :class:`Pose2` (SE(2) pose ``[x, y, psi]``, m and rad, heading wrapped to
``(-pi, pi]`` by the retraction), :class:`Point2` (a 2-D landmark, m) and :class:`Vector`,
the base of Euclidean variables of any size (a per-vehicle range bias, a clock offset, a
3-D point). Declare your own Euclidean type in one line::

    class RangeBias(Vector):
        name, dim = "range_bias", 1

or a non-Euclidean one by overriding ``retract`` (and ``body_jacobian`` for body-frame
marginals).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..geometry import wrap_angle

__all__ = ["VariableType", "Pose2", "Point2", "Vector", "vector_type", "Values"]


class VariableType:
    """Base of all variable types (see the module docstring). Subclass; never instantiate."""

    name: str = ""
    dim: int = 0

    def __init__(self):  # pragma: no cover - a misuse guard
        raise TypeError(f"{type(self).__name__} is a variable type: use the class itself, not an instance")

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if not cls.name:
            cls.name = cls.__name__.lower()
        if not isinstance(cls.dim, int) or cls.dim < 0:
            raise TypeError(f"variable type {cls.__name__}: dim must be an int >= 0, got {cls.dim!r}")

    @staticmethod
    def retract(x, delta):
        """``x (k, dim)`` moved by the tangent step ``delta (k, dim)`` (Euclidean: ``x + delta``)."""
        return x + delta

    @classmethod
    def body_jacobian(cls, x):
        """``(k, dim, dim)``: ``delta_world = T delta_body`` (identity unless overridden)."""
        return jnp.broadcast_to(jnp.eye(cls.dim, dtype=x.dtype), x.shape[:-1] + (cls.dim, cls.dim))


class Pose2(VariableType):
    """SE(2) pose ``[x, y, psi]`` (m, m, rad) in its vehicle's (or the common) frame.

    Retraction: additive in ``(x, y, psi)`` with the heading wrapped to ``(-pi, pi]``; the
    tangent ``delta = [dx, dy, dpsi]`` is in the world frame. GTSAM's ``Pose2`` tangent is in
    the body frame: ``delta_world = blockdiag(R(psi), 1) delta_body`` to first order, which
    :meth:`body_jacobian` returns (used by ``marginal_covariances(..., frame="body")``).
    """

    name = "pose"
    dim = 3

    @staticmethod
    def retract(x, delta):
        y = x + delta
        return y.at[..., 2].set(wrap_angle(y[..., 2]))

    @classmethod
    def body_jacobian(cls, x):
        c, s = jnp.cos(x[..., 2]), jnp.sin(x[..., 2])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                          jnp.stack([z, z, o], -1)], -2)


class Point2(VariableType):
    """2-D point ``[x, y]`` (m): a landmark, in the frame its factors use."""

    name = "point"
    dim = 2


class Vector(VariableType):
    """Base of Euclidean variables: subclass with ``name`` and ``dim`` (see :func:`vector_type`)."""

    name = "vector"
    dim = 0


_VECTORS: dict = {}


def vector_type(name: str, dim: int) -> type:
    """A Euclidean variable type of size ``dim`` called ``name`` (one class per name)."""
    key = (str(name), int(dim))
    if key not in _VECTORS:
        _VECTORS[key] = type(str(name).title().replace("_", ""), (Vector,), {"name": str(name), "dim": int(dim)})
    return _VECTORS[key]


class Values(NamedTuple):
    """The variables of a problem: ``poses`` ``(N, 3)``, ``points`` ``(M, 2)`` and, for other
    variable types, ``extra`` ``{type name: (count, dim)}`` (any frames).

    ``values[T]`` (``T`` a variable type or its name) is the array of type ``T``.
    """

    poses: jax.Array
    points: jax.Array
    extra: dict = {}

    def __getitem__(self, key):
        if isinstance(key, (int, slice)) or hasattr(key, "__index__"):
            return tuple.__getitem__(self, key)
        name = key if isinstance(key, str) else key.name
        if name == Pose2.name:
            return self.poses
        if name == Point2.name:
            return self.points
        try:
            return self.extra[name]
        except KeyError:
            raise KeyError(f"Values: no variables of type {name!r} (have pose, point"
                           f"{''.join(', ' + k for k in self.extra)})") from None


def as_values(values, points=None) -> Values:
    """``values`` if it is :class:`Values`, else ``Values(values, points)`` (old call style)."""
    if isinstance(values, Values):
        return values
    return Values(values, jnp.zeros((0, 2)) if points is None else points)
