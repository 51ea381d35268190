"""``vimd-prepare``: one-time dataset preparation.

Subcommands::

    vimd-prepare tartanair --root TARTANAIR --output PREPARED [--trajectories env/Easy/P000 ...]
    vimd-prepare openvins --frames IMAGE_DIR --output OUT [--trajectory traj.txt] ...
    vimd-prepare ar_table --root BAGS --cache-root CACHE [--sequences table1 ...]
        The dataset commands, implemented in :mod:`vimd.preparation.commands` (options there).
    vimd-prepare cache-depth ...
        Precompute monocular priors (implemented in :mod:`vimd.workflow.cache_depth`: it
        composes the whole config and runs a backbone, so it sits above ``vimd.data``).

Exit status: 0 on success, 2 on a dataset error (the message names the file and problem).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from vimd.data.io import DatasetError
from vimd.preparation.commands import add_commands
from vimd.vio.errors import VioError


def cmd_cache_depth(argv: list[str]) -> int:
    # Imported lazily: the backbone stack (timm, weights) is only needed for this subcommand.
    from vimd.workflow.cache_depth import main as cache_depth_main

    result = cache_depth_main(argv)
    return int(result or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vimd-prepare", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_commands(sub)
    sub.add_parser("cache-depth", help="precompute monocular priors (vimd.workflow.cache_depth)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vimd-prepare``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if argv and argv[0] == "cache-depth":
        return cmd_cache_depth(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except DatasetError as err:
        print(f"vimd-prepare {args.command}: error: {err}", file=sys.stderr)
        return 2
    except ValueError as err:  # vimd.vio errors (bad IMU, failed initialisation, ...)
        if not isinstance(err, VioError):
            raise
        print(f"vimd-prepare {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
