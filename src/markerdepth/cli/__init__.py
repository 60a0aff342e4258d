"""``markerdepth`` command line: one sub-command per module in this package.

Each module defines ``register(subparsers)`` which adds its parser and sets ``func``.
Torch is imported lazily inside the commands that need it (train, synth, export, demo), so the
runtime commands work from an install without the ``train`` extra.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ..errors import MarkerDepthError

# Order is the order in --help.
COMMANDS = (
    "demo",
    "synth",
    "train",
    "export",
    "calibrate",
    "infer",
    "baseline",
    "evaluate",
    "track",
    "locate",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="markerdepth",
        description=(
            "Range a known planar marker (picture, clock, poster, tag) from one camera image. "
            "Train a marker from its template (synth, train), range images on a CPU with the "
            "exported ONNX file (infer), compare against the thesis' power fit (baseline, "
            "evaluate), and follow it through video (track) or locate a camera from several "
            "markers (locate)."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"markerdepth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except MarkerDepthError as e:
        print(f"markerdepth {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"markerdepth {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
