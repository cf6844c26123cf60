"""``lenscal <command> ...``: the parser of every command and :func:`main` (argv) -> exit code.

Exit codes: 0 success, 2 bad input (files, options, data), 1 estimation failed. Errors are one
line on stderr; ``--debug`` shows the traceback. Every output file is written to a temporary
file and renamed, so a failed run leaves no half-written file and an existing one untouched.
"""
from __future__ import annotations

import sys
import traceback

from .._runtime import show_progress
from ..errors import EstimationError, InputError, LenscalError
from . import calibrate, evaluate, experiment, images, points, report
from .common import Parser, check_output_files

__all__ = ["main", "entry_point", "build_parser"]

# the command groups, in the order of ``lenscal --help``
COMMAND_MODULES = (calibrate, points, evaluate, images, report, experiment)


def build_parser() -> Parser:
    p = Parser(prog="lenscal", description="Metric lens-distortion calibration from chessboard corners "
               "(Ricolfe-Viala & Sanchez-Salmeron 2010), distortion first and on its own, then the pinhole model.",
               epilog="Exit codes: 0 success, 2 bad input, 1 estimation failed. --debug shows tracebacks.")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for module in COMMAND_MODULES:
        module.register_cli(sub)
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        if not argv:
            parser.print_help(sys.stderr)
            return 2
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:  # --help
            return int(e.code or 0)
        if not getattr(args, "run", None):
            raise InputError("give a command (see `lenscal --help`)")
        check_output_files(args)
        with show_progress(not getattr(args, "no_progress", False)):  # the library's long stages, on stderr
            return int(args.run(args) or 0)
    except InputError as e:
        _fail(e, debug)
        return 2
    except (EstimationError, LenscalError) as e:
        _fail(e, debug)
        return 1
    except OSError as e:
        _fail(f"{e.strerror or e}: {e.filename}" if getattr(e, "filename", None) else e, debug)
        return 2
    except KeyboardInterrupt:
        print("lenscal: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug: still one line unless --debug
        _fail(f"internal error ({type(e).__name__}: {e}); rerun with --debug and report it", debug)
        return 1


def _fail(e, debug):
    if debug:
        traceback.print_exc()
    msg = str(e).strip().replace("\n", " ") or type(e).__name__
    print(f"lenscal: error: {msg}", file=sys.stderr)


def entry_point():
    sys.exit(main())
