"""Command line: ``python -m taichigran VERB ...``.

Each verb lives in the module that does the work; the module exposes ``add_cli(subparsers)``, which
adds its sub-parser and sets ``func`` (a callable taking the parsed arguments and returning an exit
status). CLI and API are the same functions. User mistakes raise ``UserError`` and are printed as one
line with exit status 2, never as a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import SimulationError, UserError

# Modules that provide verbs, in the order --help lists them. None imports Taichi at import time.
VERB_MODULES = (
    "taichigran.run",
    "taichigran.bench",
    "taichigran.render",
    "taichigran.rte",
    "taichigran.fitting",
    "taichigran.disorder",
    "taichigran.sweep",
    "taichigran.absorption",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m taichigran",
        description="Elastic waves in granular media: a Taichi DEM simulator and its post-processing. "
        "All quantities are SI (m, s, kg, N).",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    for name in VERB_MODULES:
        importlib.import_module(name).add_cli(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"taichigran: error: {err}", file=sys.stderr)
        return 2
    except SimulationError as err:
        print(f"taichigran: simulation stopped: {err}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("taichigran: interrupted; files already written are complete", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
