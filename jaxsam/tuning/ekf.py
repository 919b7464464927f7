"""Loss (c): the innovation negative log-likelihood of the vertical EKF (paper section IV.B-C).

The filter is :func:`jaxsam.vertical.vertical_filter` (one ``lax.scan``); its innovation
NLL ``sum_k 0.5 (nu' S^-1 nu + log det 2 pi S)`` is continuously differentiable in the
noise parameters with gating on: the gates are C1 (an innovation beyond its gate inflates
its noise to the gate through a Huber-like ramp, issue 15), so a gate event that moves
with the parameters no longer makes the NLL jump. Reverse mode goes straight through the
scan (no implicit differentiation needed: a filter has no inner optimisation).

By default the NLL counts only the **sensor rows** (laser range with its eq. 22 pseudo
row, IMU, gyro: ``FilterOutput.nll_sensors``, each step's innovation density marginalised
to those rows); the rear-wheel and grid rows still update the state. Those rows re-read
the filter's own ground map, which earlier ranges built, so they are not new data, and
their noise is deliberately conservative (``FilterConfig.grid_correlation``). Counted as
data they bias the fit: on 8 simulated corridor drives, fitting from 3x off, the all-rows
NLL puts the body noise 13% high and the gyro noise 51% low (the two trade off: the gyro
innovation variance is mostly body noise); the sensor-rows NLL puts all four within 5%.

Only some of the filter's noise parameters have a simulated truth
(:class:`jaxsam.simulation.vertical.SensorNoise`: ``range``, ``imu``, ``gyro``, ``body``);
the others (model-error terms: grid, wheel, slope, ...) have none, so :func:`vertical_nll_loss`
tunes a chosen subset and holds the rest.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..vertical import NoiseParams as VerticalNoise
from ..vertical import vertical_filter

__all__ = ["VERTICAL_TRUE_FIELDS", "vertical_nll_loss", "vertical_params"]

#: filter parameters with a simulated counterpart of the same name in ``SensorNoise``
VERTICAL_TRUE_FIELDS = ("range", "imu", "gyro", "body")


def vertical_params(log_params: dict, fixed: VerticalNoise | None = None) -> VerticalNoise:
    """Filter :class:`~jaxsam.vertical.NoiseParams` with ``exp(log_params[name])`` replacing
    the named fields of ``fixed`` (default: the filter's defaults).

    Raises:
        ValueError: an unknown field name.
    """
    fixed = VerticalNoise() if fixed is None else fixed
    bad = [k for k in log_params if k not in VerticalNoise._fields]
    if bad:
        raise ValueError(f"vertical_params: unknown noise parameter(s) {bad}; "
                         f"known: {VerticalNoise._fields}")
    return fixed._replace(**{k: jnp.exp(v) for k, v in log_params.items()})


def vertical_nll_loss(vehicle, prior=None, config=None, fixed: VerticalNoise | None = None,
                      rows: str = "sensors"):
    """``loss(log_params: dict name -> log sigma, inputs) -> NLL per step`` of the vertical EKF.

    ``inputs`` is one run's :class:`~jaxsam.vertical.FilterInputs` (a batch for
    :func:`jaxsam.tuning.tune` has a leading axis on every leaf). ``rows``: ``"sensors"``
    (default, ``FilterOutput.nll_sensors``, see the module doc) or ``"all"`` (``nll``).

    Raises:
        ValueError: ``rows`` is neither.
    """
    if rows not in ("sensors", "all"):
        raise ValueError(f"vertical_nll_loss: rows must be 'sensors' or 'all', got {rows!r}")

    def loss(log_params, inputs):
        out = vertical_filter(vertical_params(log_params, fixed), inputs, vehicle, prior, config)
        nll = out.nll_sensors if rows == "sensors" else out.nll
        return nll / inputs.dx.shape[0]

    return loss
