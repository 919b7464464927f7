"""Experiments behind the ``jaxsam`` subcommands (each: ``add_arguments``, ``run``)."""
