"""The lost-track detector (issue 15): a run has lost track when its pitch error stays beyond
``n_sigma`` of the filter's own sigma, or beyond ``max_error``, for longer than
``min_duration``. Needs the truth (experiments, tests); the filter's own truth-free detector
is the IMU-gate run of :func:`jaxsam.vertical.filter_step` (``Flags.reinit``)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._model import DEG

__all__ = ["LostTrack", "lost_track"]


class LostTrack(NamedTuple):
    """``lost`` (``(...)``): the run lost track; ``first`` (``(...)``): the first step of the
    first too-long excursion (-1 if none); ``longest`` (``(...)``): its longest excursion
    (s); ``beyond`` (``(..., T)``): the steps beyond the bound."""

    lost: Bool[Array, "..."]
    first: Int[Array, "..."]
    longest: Float[Array, "..."]
    beyond: Bool[Array, "... T"]


def lost_track(error: Float[Array, "... T"], sigma: Float[Array, "... T"], dt: float, *,
               n_sigma: float = 3.0, max_error: float = 2.0 * DEG,
               min_duration: float = 1.0) -> LostTrack:
    """Detect lost runs from the pitch error ``error`` (rad) and the filter's pitch sigma
    ``sigma`` (rad) over time (last axis, step ``dt`` s): a step is beyond when
    ``|error| > n_sigma * sigma`` **or** ``|error| > max_error``; a run is lost when more than
    ``min_duration / dt`` consecutive steps are beyond."""
    error = jnp.asarray(error, dtype=float)
    sigma = jnp.broadcast_to(jnp.asarray(sigma, dtype=float), error.shape)
    beyond = (jnp.abs(error) > n_sigma * sigma) | (jnp.abs(error) > max_error)
    limit = min_duration / dt
    T = error.shape[-1]

    def one(b):
        def body(c, xs):
            run, longest, first = c
            k, bk = xs
            run = jnp.where(bk, run + 1, 0)
            first = jnp.where((first < 0) & (run > limit), k - run + 1, first)
            return (run, jnp.maximum(longest, run), first), None

        (_, longest, first), _ = jax.lax.scan(body, (0, 0, -1), (jnp.arange(T), b))
        return longest, first

    flat = beyond.reshape(-1, T)
    longest, first = jax.vmap(one)(flat)
    shape = error.shape[:-1]
    longest = longest.reshape(shape)
    return LostTrack(lost=longest > limit, first=first.reshape(shape),
                     longest=longest.astype(float) * dt, beyond=beyond)
