"""Subcommands of the ``livepose`` console script (see :mod:`livepose.core.cli`)."""
