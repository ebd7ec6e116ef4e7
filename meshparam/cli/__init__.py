"""The ``meshparam`` command line (DESIGN.md section 1).

One module per subcommand (:mod:`.sphere`, :mod:`.solid` for tetrahedralize and ball, :mod:`.demo`,
:mod:`.apps` for partition and hollow, :mod:`.resample`, :mod:`.correspond`, :mod:`.volume`,
:mod:`.batch`; the filter layer's list, describe, apply and run are in :mod:`meshparam.filters.cli`),
:mod:`.common` for what they share, and :mod:`.dispatch` for the parser and the exit codes.
"""
from .dispatch import build_parser, main

__all__ = ["main", "build_parser"]
