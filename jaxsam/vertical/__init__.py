"""The vertical EKF: pitch, suspension and ground from two lasers, an IMU and the wheels
(paper section IV.B-C, MODEL.md section 2), as one ``jax.lax.scan``; and its baselines.

Model and conventions: :mod:`jaxsam.vertical._model`; the filter (pure ``predict``,
``gate``, ``update`` on a ``FilterState``): :mod:`._filter`; the ground grid (``read``,
``write``): :mod:`._grid`; baselines: :mod:`._baselines`; the lost-track detector:
:mod:`._lost`; settings that follow the terrain roughness: :mod:`._roughness`. Simulation: :mod:`jaxsam.simulation.vertical`.
"""

from ._baselines import (
    BaselineOutput as BaselineOutput,
    flat_ground as flat_ground,
    grid_profile as grid_profile,
    imu_only as imu_only,
)
from ._filter import (
    FilterConfig as FilterConfig,
    FilterInputs as FilterInputs,
    FilterOutput as FilterOutput,
    FilterState as FilterState,
    Flags as Flags,
    Prior as Prior,
    config_for as config_for,
    default_prior as default_prior,
    filter_step as filter_step,
    gate as gate,
    innovation_nll as innovation_nll,
    make_inputs as make_inputs,
    predict as predict,
    update as update,
    vertical_filter as vertical_filter,
)
from . import _model as model  # the measurement model (pure functions), public as jaxsam.vertical.model
from ._grid import Grid as Grid
from ._grid import read as grid_read
from ._grid import write as grid_write
from ._lost import lost_track as lost_track
from ._roughness import roughness_config as roughness_config
from ._roughness import roughness_noise as roughness_noise
from ._roughness import roughness_prior_sigmas as roughness_prior_sigmas
from ._model import (
    NoiseParams as NoiseParams,
    Vehicle as Vehicle,
    group_labels as group_labels,
    laser_vector as laser_vector,
    measure as measure,
    measurement_labels as measurement_labels,
    predict_state as predict_state,
    rear_wheel_height as rear_wheel_height,
    rot_pitch as rot_pitch,
    state_names as state_names,
)

filter = vertical_filter  # noqa: A001  (the name the tuning code uses: jaxsam.vertical.filter)
