"""The command line, ``lenscal <command>``: :func:`main` (argv) -> exit code; one module per
command group (:mod:`.calibrate`, :mod:`.photos`, :mod:`.points`, :mod:`.evaluate`, :mod:`.images`,
:mod:`.report`, :mod:`.experiment`), shared pieces in :mod:`.common`. ``argparse`` lives only here.
"""
from .main import build_parser, entry_point, main
from .points import points_csv, read_points_csv

__all__ = ["main", "entry_point", "build_parser", "read_points_csv", "points_csv"]
