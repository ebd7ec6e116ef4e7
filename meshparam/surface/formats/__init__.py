"""The surface file formats, one module each (:mod:`.obj`, :mod:`.off`, :mod:`.ply`, :mod:`.stl`): ``read_<fmt>(data,
name) -> (V, F)`` on the file's bytes and ``write_<fmt>(fh, V, F, ...)`` on an open binary file; :mod:`.common`
holds what the readers share. :mod:`meshparam.surface.io` picks one by extension.
"""
