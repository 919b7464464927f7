"""Filter settings that follow the terrain roughness (issue 15: an honest start prior and
process noise on slope and height).

Terrain model: a stationary Gaussian height field of std ``sigma`` (m) with the Gaussian
correlation ``C(r) = sigma^2 exp(-r^2 / (2 ell^2))`` of length ``ell`` (m), which is what
:func:`jaxsam.simulation.terrain.rough` builds (white noise filtered by
``exp(-k^2 ell^2 / 4)``). Closed forms used here:

- slope std ``sigma / ell``;
- wheel-line pitch (``(z_r - z_f) / b``, wheel base ``b``) std
  ``sigma sqrt(2 (1 - exp(-b^2 / 2 ell^2))) / b``;
- over a distance ``D`` along the ground, the slope change has variance
  ``2 (sigma^2 / ell^2)(1 - (1 - D^2/ell^2) exp(-D^2 / 2 ell^2))`` and the height's departure
  from the line through the start point with its slope has variance
  ``sigma^2 (2 (1 - e) + D^2/ell^2 - 2 (D^2/ell^2) e)``, ``e = exp(-D^2 / 2 ell^2)``.

The filter's ground elements follow a random walk in slope and height per metre
(``NoiseParams.slope``, ``NoiseParams.height``). We match the walk to the field at
``D = ell`` (the shortest distance over which the field decorrelates): ``q_s^2 ell`` = the
slope-change variance there, ``q_h^2 ell`` = the height-departure variance there. Over a
few centimetres (one step) the walk is then conservative, over ``ell`` exact.

**Height walk calibration (issue 15, fourth pass).** Matched that way, the height walk is
too small for the filter's pitch: on 20 seeded rough drives the part of the pitch error not
explained by the IMU bias (``e_theta - (P_tb / P_bb) e_bias``) was 1.5-2x its predicted
sigma (NEES 1.6-2.5 by quarter of the run), the filter's pitch-bias regression decayed from
-0.9 to -0.6 while the true relation stays -1, and 3 of 20 runs were lost (3-sigma clause).
The IMU, gyro and suspension alone are consistent there (NEES 0.91-1.01 with both lasers
off): the lasers' element heights were overconfident, so every range tied the pitch too
tightly to a predicted hit height. ``height_gain`` (default 5) scales the matched walk:
x2 gives NEES 1.2-1.7 and 3 lost, x3 1.0-1.3 and 1 lost, x5 0.84-1.24 and none, with the
regression at -0.95..-0.99 and the non-bias pitch error RMS 0.16-0.18 deg (0.27-0.33 at
x1) (``benchmarks/vertical_nees/rough_decomp.py``). The 200 runs of ``jaxsam vertical
--scenario rough`` (other seeds) are the check: lost 0.150 -> 0.000, pitch RMSE 0.519 ->
0.476 deg. What the larger walk stands for beyond the field's own departure from a line
(the hit sliding over the lee of a crest by less than the jump test, the footprint on
curved ground) is not separated: a calibration, not a derivation.
"""

from __future__ import annotations

import numpy as np

from ._model import NoiseParams, Vehicle

__all__ = ["roughness_noise", "roughness_prior_sigmas", "roughness_config"]


def roughness_noise(sigma: float, length: float, base: NoiseParams | None = None,
                    height_gain: float = 5.0) -> NoiseParams:
    """``base`` (default :class:`NoiseParams()`) with ``slope`` (1/sqrt(m)) and ``height``
    (m/sqrt(m)) raised to the random walk matching a Gaussian field of std ``sigma`` (m)
    and correlation length ``length`` (m) (module docstring), the height walk times
    ``height_gain`` (the calibration in the module docstring; 1 = the matched walk); never
    lowered."""
    base = NoiseParams() if base is None else base
    if sigma <= 0:
        return base
    e = np.exp(-0.5)
    q_s = (sigma / length) * np.sqrt(2.0 / length)          # slope change at D = ell: 2 s^2/l^2
    q_h = sigma * np.sqrt((3.0 - 4.0 * e) / length) * height_gain  # departure at D = ell
    return base._replace(slope=max(float(base.slope), float(q_s)),
                         height=max(float(base.height), float(q_h)))


def roughness_prior_sigmas(vehicle: Vehicle, sigma: float, length: float) -> dict:
    """Keyword arguments of :func:`jaxsam.vertical.default_prior` for a start on a Gaussian
    field (module docstring): the wheel-line pitch, the element slope, the start patch's
    relative height and slope, each at least the level-start defaults; the ground under the
    beams independent of the start's wheel line (a rough start's tilt is its own bump)."""
    if sigma <= 0:
        return {}
    b = vehicle.wheel_dist
    rel = sigma * np.sqrt(2.0 * (1.0 - np.exp(-b * b / (2.0 * length * length))))
    return dict(sigma_alpha=float(np.arctan(rel / b)), sigma_slope=float(sigma / length),
                sigma_h=float(max(0.02, rel)), patch_sigma=float(rel),
                patch_slope_sigma=float(sigma / length), ground_follows_patch=False)


def roughness_config(sigma: float, length: float) -> dict:
    """Keyword arguments of :class:`jaxsam.vertical.FilterConfig` for a Gaussian field: the
    element's line holds over the correlation length (``line_length``)."""
    return {} if sigma <= 0 else dict(line_length=float(length))
