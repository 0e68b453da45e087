"""The ``pushpredict`` command-line tool: one command, many subcommands.

Each subcommand lives in a module of :mod:`pushpredict.commands` exposing
``register(subparsers)``; it adds a parser whose ``func(args) -> int`` runs it.
Errors derived from :class:`~pushpredict_core.errors.PushPredictError` (and
argument errors) print one line ``pushpredict <cmd>: error: ...`` on stderr
and exit with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from pushpredict_core.errors import PushPredictError
from pushpredict_data.outputs import Terminated

# Subcommand modules, in the order they appear in --help.  A module that fails
# to import because an optional extra (e.g. pybullet, rclpy) is missing is
# reported when its command is used, not at start-up.
COMMAND_MODULES = (
    "pushpredict.commands.import_mit",
    "pushpredict.commands.bag",
    "pushpredict.commands.simulate",
    "pushpredict.commands.learn",
    "pushpredict.commands.diagnose",
    "pushpredict.commands.experiment",
    "pushpredict.commands.ros",
    "pushpredict.commands.tracker",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="pushpredict",
        description="Learn and serve forward models of pushed objects (Kopicki et al.).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("pushpredict.commands"):
                continue  # not written yet
            raise
        mod.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PushPredictError as exc:
        print(f"pushpredict {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # Output piped into e.g. `head`: stop quietly, as POSIX tools do.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Terminated:
        print(f"pushpredict {args.command}: terminated (SIGTERM); unfinished output removed", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"pushpredict {args.command}: interrupted", file=sys.stderr)
        return 130
    except (OSError, MemoryError) as exc:
        # Environment faults (unwritable folder, disk full, out of memory): one line, exit 2.
        print(f"pushpredict {args.command}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
