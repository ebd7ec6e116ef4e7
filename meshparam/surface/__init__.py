"""Triangle surfaces: reading and writing (:mod:`.io`, :mod:`.textscan`), validation (:mod:`.validation`),
the Laplacians of CEM and SEM (:mod:`.laplacian`), fold checks and repair (:mod:`.bijectivity`, App. B),
the distortion measures of Sec. 6 (:mod:`.metrics`), and what a sphere map is used for afterwards:
texture coordinates (:mod:`.uv`), resampling onto an icosphere (:mod:`.resample`) and correspondence
between two surfaces (:mod:`.correspond`).
"""
