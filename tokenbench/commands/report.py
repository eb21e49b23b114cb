"""`tokenbench report DIR`: regenerate DIR/report.md (and DIR/plots/*.png) from DIR/results.csv alone."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ..errors import UsageError


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "report", help="regenerate report.md and plots from a run's results.csv",
        description="Rebuild DIR/report.md (tables mirroring the SToRM paper's, beside its published "
                    "numbers) and DIR/plots/*.png from DIR/results.csv alone.",
    )
    p.add_argument("dir", type=Path, help="a run directory (holding results.csv)")
    p.add_argument("--out", type=Path, help="where to write the report (default: DIR/report.md)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from ..run.report import write_report
    from ..run.results import SchemaError

    if not (args.dir / "results.csv").is_file():
        raise UsageError(f"{args.dir} holds no results.csv (is it a `tokenbench run` output directory?)")
    try:
        out = write_report(args.dir, plots=not args.no_plots, out=args.out)
    except SchemaError as err:
        raise UsageError(str(err)) from None
    print(f"tokenbench report: wrote {out}", file=sys.stderr)
    return 0
