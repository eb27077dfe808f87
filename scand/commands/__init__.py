"""Subcommands of the ``scand`` CLI, one module each, each with ``register(subparsers)``."""
