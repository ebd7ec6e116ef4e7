"""Tetrahedral solids: reading and writing (:mod:`.io`, with the header walk of :mod:`.counts`), validation
(:mod:`.validation`), the volumetric Laplacians and volumes of VSEM (:mod:`.laplacian`), inverted-tet
checks and the volume measures (6.1), (6.2) (:mod:`.bijectivity`), tetrahedralization by fTetWild
(:mod:`.tetrahedralize`, run in a child process by :mod:`._ftetwild_child`) and the volume grid of a ball
map (:mod:`.resample`).
"""
