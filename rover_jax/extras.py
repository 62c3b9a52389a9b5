"""Optional dependencies: the extras of pyproject.toml, and what a command does without them.

A command whose figures are a by-product (identify, tune, sweep, montecarlo, reproduce)
skips them with one line on stderr and writes every computed result; one whose asked-for
output needs an extra (`simulate --plot`, `simulate --out run.parquet`) stops before the work
starts. The library raises `MissingExtra`; the command line turns it into exit status 2 and
one line.
"""

from __future__ import annotations

import importlib
import sys

from .errors import InputError

__all__ = ["EXTRAS", "MissingExtra", "available", "require", "skipped_note", "figures_wanted"]

# extra -> the module it installs.
EXTRAS = {"plot": "matplotlib", "parquet": "pyarrow", "ros": "rosbags"}


class MissingExtra(InputError):
    """An optional dependency is not installed. str() is one line naming the pip command."""

    def __init__(self, extra: str, needed_for: str):
        self.extra, self.module, self.needed_for = extra, EXTRAS[extra], needed_for
        super().__init__(f"{needed_for} needs {self.module}, which is not installed (install "
                         f"the {extra} extra: pip install 'rover-jax[{extra}]')")


def available(extra: str) -> bool:
    """Whether the module of `extra` imports. Importing it is the only reliable test: a
    package can be found on the path and still fail to import (a broken or partial install)."""
    try:
        importlib.import_module(EXTRAS[extra])
    except ImportError:
        return False
    return True


def require(extra: str, needed_for: str) -> None:
    """Raise MissingExtra unless `extra` is installed; needed_for names what needs it
    ("--plot", "a Parquet log")."""
    if not available(extra):
        raise MissingExtra(extra, needed_for)


def skipped_note(extra: str = "plot", what: str = "figures") -> str:
    """The one line a command prints when it skips a by-product for want of an extra."""
    return f"{EXTRAS[extra]} is not installed: {what} skipped (pip install 'rover-jax[{extra}]')"


def figures_wanted(no_plots: bool, stream=None) -> bool:
    """Whether a command whose figures are a by-product draws them: not with --no-plots, and
    not without matplotlib, which it says in one line on `stream` (stderr), once, before
    the work starts, so that the user knows what the run will and will not write."""
    if no_plots:
        return False
    if available("plot"):
        return True
    print(skipped_note(), file=sys.stderr if stream is None else stream, flush=True)
    return False
