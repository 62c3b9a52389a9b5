"""The `rover-jax` command line: one entry point, one subcommand per module.

Each subcommand lives in a module exposing `add_parser(subparsers)` and `run(args) -> int`.
Modules are imported lazily: a command pays only for its own imports. Exit status
(docs/interfaces.md): 0 success, 2 bad input (an `InputError`, one line on stderr, no
traceback), 1 anything else.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

# Every bad-input error of the library derives from InputError; main() prints it as one line
# and exits with status 2. UsageError stays importable from here too.
from ..errors import InputError, UsageError  # noqa: F401

# Commands whose work is a batch of rollouts (identify: its segments): they get one CPU
# device per core (`rover_jax.devices`), asked for before JAX starts.
BATCH_COMMANDS = ("bench", "identify", "tune", "sweep", "montecarlo")
# Commands whose time is mostly compilation (a few rollouts, identify's residual and
# Jacobian programs, design's gradient program: about half of a 10 s design's time): they
# ask XLA for its faster-compiling loop emitters
# (`rover_jax.devices.prefer_fast_compile`).
COMPILE_BOUND_COMMANDS = ("identify", "simulate", "reproduce", "design")
# Commands that can run as one of several processes (`--distributed`, rover_jax.cli.distributed).
DISTRIBUTED_COMMANDS = ("tune", "sweep", "montecarlo")

# Subcommand modules, in the order they appear in --help.
SUBCOMMAND_MODULES = (
    "rover_jax.cli.simulate",
    "rover_jax.cli.convert",
    "rover_jax.cli.identify",
    "rover_jax.cli.design",
    "rover_jax.cli.tune",
    "rover_jax.cli.reproduce",
    "rover_jax.cli.bench",
)



def _missing(err: ModuleNotFoundError, name: str) -> bool:
    """True if `err` says that `name` itself (or a package above it) does not exist, as
    opposed to the module existing and failing to import something else."""
    missing = err.name or ""
    return name == missing or name.startswith(missing + ".")


def _load_modules():
    modules = []
    for name in SUBCOMMAND_MODULES:
        try:
            modules.append(importlib.import_module(name))
        except ModuleNotFoundError as err:
            if not _missing(err, name):
                raise
    return modules


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (docs/interfaces.md), still status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default, unless the help already names it or there
    is none to show (a flag that is off, an option that is unset or empty)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        # `is`, not `in`: 0 == False, and a default of 0 is worth showing.
        unset = default is None or default is False or default is argparse.SUPPRESS or (
            isinstance(default, (list, str)) and not default)
        if "%(default)" in text or "(default" in text or unset:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


class RawHelpFormatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """HelpFormatter that prints the description and epilog as written (simulate's
    excitation program is a table)."""


def _with_defaults(parser: argparse.ArgumentParser) -> None:
    # Set here, for every subcommand, so that no module can forget it; one that asked for a
    # raw description keeps it.
    raw = issubclass(parser.formatter_class, argparse.RawDescriptionHelpFormatter)
    parser.formatter_class = RawHelpFormatter if raw else HelpFormatter


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="rover-jax",
        description="Differentiable JAX simulator of a planar planetary rover: simulate, "
                    "identify, tune, benchmark.")
    try:
        from .. import __version__
        parser.add_argument("--version", action="version", version=f"rover-jax {__version__}")
    except ImportError:  # pragma: no cover
        pass
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _load_modules():
        before = set(subparsers.choices)
        module.add_parser(subparsers)
        for name in set(subparsers.choices) - before:
            sub = subparsers.choices[name]
            if sub.get_default("_run") is None:
                sub.set_defaults(_run=module.run)
            _with_defaults(sub)
    return parser


def _one_line(message: str) -> str:
    return " ".join(str(message).split()) or "bad input"


def main(argv=None) -> int:
    """Run the command line; returns the exit status (the console script exits with it)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse: 2 on a usage error, 0 for --help
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    run = getattr(args, "_run", None)
    if run is None:
        parser.print_help(sys.stderr)
        return 2
    from . import distributed as launch

    several = args.command in DISTRIBUTED_COMMANDS and launch.wanted(args)
    if several and not launch.is_child():
        return launch.supervise(argv, args)
    from ..devices import (
        chunk_size,
        enable_compilation_cache,
        expose_cpu_cores,
        prefer_fast_compile,
    )

    prefer_fast_compile(compile_bound=args.command in COMPILE_BOUND_COMMANDS)
    if args.command in BATCH_COMMANDS:
        expose_cpu_cores()
    try:
        chunk_size()  # a malformed ROVER_JAX_CHUNK stops the command before any work
    except ValueError as err:
        print(f"rover-jax: error: {err}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    from ..distributed import PeerLost, process_count, process_index, start

    try:
        if several:
            start(launch.settings(args))
            launch.joined(process_index(), process_count())
        status = run(args)
    except InputError as err:
        print(f"rover-jax: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except PeerLost as err:
        # Out at once: JAX's exit handler would wait for the lost process at its shutdown
        # barrier. Everything written so far is complete (results are renamed into place).
        print(f"rover-jax: error: {_one_line(err)}{launch.resumable(args)}", file=sys.stderr,
              flush=True)
        sys.stdout.flush()
        os._exit(launch.LOST)
    except KeyboardInterrupt:
        print("rover-jax: interrupted", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - anything else is a bug or an environment failure
        traceback.print_exc()
        return 1
    return 0 if status is None else int(status)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
