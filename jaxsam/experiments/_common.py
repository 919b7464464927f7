"""The drivers' shared helpers, re-exported from :mod:`jaxsam.io.report` (their home)."""

from ..io.report import (TIMING_KEYS, Timer, command_context, log, metrics_envelope, out_dir,  # noqa: F401
                         save_figure, write_json, write_metrics)
