"""Subcommands of the ``armreg`` command line, one module each (``add_subparser``)."""
