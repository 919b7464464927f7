"""Laser scans to 3D points with the full pose, and the cross-section used for line extraction.

Frames (shared with :mod:`jaxsam.simulation.terrain`): world ``x`` forward, ``y`` left,
``z`` up (m). A **full pose** is a row ``[x, y, psi, z, pitch]``: ``x, y, psi`` the
horizontal pose (from C-SAM), ``z`` the height of the vehicle reference point and ``pitch``
the body pitch (from the vertical filter); roll is zero, as in the paper. Pitch follows
MODEL.md's ``R_p`` (eq. 16-19): positive pitch turns the nose **down**.

A laser is mounted at ``offset`` (body frame ``[forward, left, up]``, m, from the reference
point) and tilted down by ``tilt`` (rad). Beam ``k`` lies in the laser's scan plane at
bearing ``angles[k]`` (0 = centre beam, positive to the left), so a scan is a line across
the direction of motion on the ground ahead. With range ``r`` the hit point is

    p = [x, y, z] + R_z(psi) R_p(pitch) (offset + r R_p(tilt) [cos a, sin a, 0])   (MODEL eq. 15-16)
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

__all__ = ["LaserMount", "full_pose", "pitch_rotation", "body_rotation", "beam_rays",
           "scan_points", "cross_section"]


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class LaserMount(eqx.Module):
    """A 2D scanner on the vehicle, tilted down (SICK LMS200-like defaults).

    Attributes:
        offset: ``(3,)`` laser origin in the body frame ``[forward, left, up]`` (m).
        tilt: ``()`` downward tilt of the scan plane (rad, positive = down).
        angles: ``(N,)`` beam bearings in the scan plane (rad; 0 = centre, + = left).
        max_range: ``()`` readings at or beyond this are "no return" (m).
        min_range: ``()`` readings below this are invalid (m).
    """

    offset: Float[Array, "3"]
    tilt: Float[Array, ""]
    angles: Float[Array, "N"]
    max_range: Float[Array, ""]
    min_range: Float[Array, ""]

    def __init__(self, offset=(0.3, 0.0, 0.5), tilt=np.deg2rad(20.0), angles=None,
                 max_range=8.0, min_range=0.05):
        if angles is None:
            angles = np.deg2rad(np.linspace(-90.0, 90.0, 181))
        self.offset = jnp.asarray(offset, dtype=float)
        self.tilt = jnp.asarray(tilt, dtype=float)
        self.angles = jnp.asarray(angles, dtype=float)
        self.max_range = jnp.asarray(max_range, dtype=float)
        self.min_range = jnp.asarray(min_range, dtype=float)
        if self.offset.shape != (3,):
            raise ValueError(f"LaserMount.offset must have shape (3,), got {self.offset.shape}")
        if self.tilt.shape != () or self.max_range.shape != () or self.min_range.shape != ():
            raise ValueError("LaserMount.tilt, max_range and min_range must be scalars")
        if self.angles.ndim != 1 or self.angles.shape[0] < 2:
            raise ValueError(f"LaserMount.angles must have shape (N,) with N >= 2, "
                             f"got {self.angles.shape}")
        if _concrete(self.max_range) and not float(self.max_range) > float(self.min_range) >= 0:
            raise ValueError(f"LaserMount needs max_range > min_range >= 0 m, got "
                             f"{float(self.max_range)}, {float(self.min_range)}")
        for name in ("offset", "tilt", "angles"):
            v = getattr(self, name)
            if _concrete(v) and not bool(jnp.all(jnp.isfinite(v))):
                raise ValueError(f"LaserMount.{name} contains NaN or inf")

    @property
    def n_beams(self) -> int:
        return int(self.angles.shape[0])


def full_pose(xy_psi: Float[Array, "... 3"], z: Float[Array, "..."],
              pitch: Float[Array, "..."]) -> Float[Array, "... 5"]:
    """Stack horizontal poses ``[x, y, psi]`` with height and pitch into ``[x, y, psi, z, pitch]``."""
    xy_psi = jnp.asarray(xy_psi, dtype=float)
    z = jnp.asarray(z, dtype=float)
    pitch = jnp.asarray(pitch, dtype=float)
    if xy_psi.shape[-1:] != (3,) or z.shape != xy_psi.shape[:-1] or pitch.shape != z.shape:
        raise ValueError(f"full_pose: xy_psi {xy_psi.shape}, z {z.shape}, pitch {pitch.shape}: "
                         f"expected (..., 3), (...), (...)")
    return jnp.concatenate([xy_psi, z[..., None], pitch[..., None]], axis=-1)


def pitch_rotation(theta: Float[Array, ""]) -> Float[Array, "3 3"]:
    """``R_p(theta)`` of MODEL.md eq. 19: ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]``."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    o, i = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, o, s]), jnp.stack([o, i, o]), jnp.stack([-s, o, c])])


def body_rotation(psi: Float[Array, ""], pitch: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Body-to-world rotation ``R_z(psi) R_p(pitch)`` (roll zero)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    o, i = jnp.zeros_like(c), jnp.ones_like(c)
    rz = jnp.stack([jnp.stack([c, -s, o]), jnp.stack([s, c, o]), jnp.stack([o, o, i])])
    return rz @ pitch_rotation(pitch)


def beam_rays(pose: Float[Array, "5"], mount: LaserMount
              ) -> tuple[Float[Array, "3"], Float[Array, "N 3"]]:
    """World origin ``(3,)`` and unit beam directions ``(N, 3)`` of one scan at ``pose``."""
    R = body_rotation(pose[2], pose[4])
    origin = pose[jnp.array([0, 1, 3])] + R @ mount.offset
    a = mount.angles
    beams = jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], -1)  # laser frame
    dirs = beams @ (R @ pitch_rotation(mount.tilt)).T
    return origin, dirs


def scan_points(ranges: Float[Array, "N"], pose: Float[Array, "5"], mount: LaserMount
                ) -> tuple[Float[Array, "N 3"], Bool[Array, "N"]]:
    """World points ``(N, 3)`` of one scan and their validity ``(N,)``.

    Invalid: non-finite range, ``>= max_range`` (no return) or ``< min_range``; their
    points are NaN. vmap over scans for a batch.
    """
    ranges = jnp.asarray(ranges, dtype=float)
    origin, dirs = beam_rays(pose, mount)
    valid = jnp.isfinite(ranges) & (ranges < mount.max_range) & (ranges >= mount.min_range)
    valid = valid & jnp.all(jnp.isfinite(pose))
    r = jnp.where(valid, ranges, 0.0)
    pts = origin[None, :] + r[:, None] * dirs
    return jnp.where(valid[:, None], pts, jnp.nan), valid


def cross_section(points: Float[Array, "N 3"], pose: Float[Array, "5"]) -> Float[Array, "N 2"]:
    """``[lateral, height]`` (m) of world points: lateral along the vehicle's horizontal left
    axis from the pose position, height = world ``z``. Line slopes in this plane are slopes
    against the world horizontal, across the direction of motion."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    lat = -s * (points[:, 0] - pose[0]) + c * (points[:, 1] - pose[1])
    return jnp.stack([lat, points[:, 2]], -1)
