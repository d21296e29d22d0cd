"""`hil recover FILE.mf4`: the .mf4 of a recording killed before it closed, written from the spool it left."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.errors import TraceError

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover", help="write the .mf4 of a recording killed before it closed, from the spool it left",
        description="`--record FILE.mf4` (hil run, hil demo, plant-emulator) spools the frames to FILE.mf4.spool "
                    "while the loop runs and writes FILE.mf4 from it when the recording closes. A process killed "
                    "before that (SIGKILL, a crash) leaves the spool and no FILE.mf4; this writes FILE.mf4 from it, "
                    "the raw frames as a closed recording holds them, and removes the spool. Lost with the process: "
                    "what it had not yet handed to the kernel (its 8 KiB write buffer at most) and a last frame cut "
                    "in two (said). Not there: the sidecar and the daemon's decoded channels, which hil run writes "
                    "after the recording closed; hil replay FILE.mf4 --config ... --controller ... replays the frames.",
        epilog="example:\n  hil recover run.mf4\n\n"
               "exit status: 0 written, 2 no spool, a spool still being written or not one, FILE.mf4 there already "
               "(never overwritten), or no asammdf",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", type=Path, metavar="FILE.mf4", help="the recording (or its FILE.mf4.spool)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hil.trace.mf4_frames import recover_mf4
    try:
        path, frames, cut_bytes = recover_mf4(args.trace)
    except ImportError as exc:  # no asammdf: the message names the extra (hil.lazy_mf4)
        print(f"hil recover: {args.trace}: {exc}", file=sys.stderr)
        return 2
    except (TraceError, OSError) as exc:
        print(f"hil recover: {exc}", file=sys.stderr)
        return 2
    cut = f"; a last frame cut short ({cut_bytes} bytes) left out" if cut_bytes else ""
    print(f"hil recover: {path}: {frames} frames written from its spool{cut}")
    return 0
