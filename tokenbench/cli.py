"""`tokenbench` command line: discovers the sub-commands in `tokenbench.commands`."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from collections.abc import Sequence

from . import __version__, commands
from .errors import UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tokenbench",
        description="Closed-loop driving benchmark for visual-token reducers in MLLMs.",
    )
    parser.add_argument("--version", action="version", version=f"tokenbench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # Headless rendering: the `dummy` SDL driver gives black frames in highway-env.
    if os.environ.get("SDL_VIDEODRIVER", "offscreen") == "dummy":
        print("tokenbench: warning: SDL_VIDEODRIVER=dummy renders black frames; using offscreen",
              file=sys.stderr)
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as err:
        parser.exit(2, f"tokenbench: error: {err}\n")
    except KeyboardInterrupt:
        print("tokenbench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
