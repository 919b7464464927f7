"""The error types of jaxsam's input and output layer, one per layer.

``jaxsam.cli.main`` turns each of these (and any ``OSError`` or ``ValueError``) into one
line on stderr and exit code 2; ``--debug`` shows the traceback instead.

- :class:`InputError`: a malformed input file; the message names the file (and the line).

  - :class:`jaxsam.io.g2o.G2oError`: a g2o file;
  - :class:`MrclamError`: an MR.CLAM data-set folder.
- :class:`jaxsam.io.atomic.OutputError`: an output path that cannot be written.
"""

from __future__ import annotations

__all__ = ["InputError", "MrclamError"]


class InputError(ValueError):
    """A malformed or unreadable input; the message names the file and, where there is one,
    the 1-based line (``"<file>:<line>: <problem>"``)."""


class MrclamError(InputError):
    """A malformed MR.CLAM data-set folder (a missing robot file, duplicate barcodes, rows out
    of order, ...); the message names the file and the line."""
