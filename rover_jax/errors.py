"""Bad input, as the library reports it: one base class, so that the command line maps every
kind to exit status 2 in one place (`rover_jax.cli.main`) and a caller of the library can
catch them all.

Each module subclasses `InputError` for its own kind (a bad parameter, log, terrain spec, a
missing optional dependency); `UsageError` is for inconsistent options and other input that
the argument parser cannot see. Every message is one line that names what is wrong.
"""

from __future__ import annotations

__all__ = ["InputError", "UsageError"]


class InputError(ValueError):
    """Input the library cannot work with; str() is one line naming what is wrong."""


class UsageError(InputError):
    """Bad command-line or job input that argparse cannot see (inconsistent options, a rate
    that does not divide the step, a scenario that names no known rover...)."""
