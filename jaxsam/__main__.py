"""``python -m jaxsam``: the same command line as the ``jaxsam`` script."""

from .cli import main

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
