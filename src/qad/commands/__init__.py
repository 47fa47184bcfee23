"""Subcommands of ``qad``: each module defines ``register(subparsers)`` and sets ``func``.

Shared flags live in :mod:`qad.commands.common` so that every command spells them the same.
"""
