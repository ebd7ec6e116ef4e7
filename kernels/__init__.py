"""OpenCL C sources of meshparam (installed as ``meshparam.kernels``); see issue 4.

Package data only: ``common.h`` (fp64 pragma, helpers), ``triangle.cl`` (per-face areas,
cotangent and stretch weights), ``tetrahedron.cl`` (per-tet volumes, cotangent and stretch edge
weights, stretch factors), ``gather.cl`` (accumulation into a fixed CSC pattern). Every
``__kernel`` has a NumPy twin of the same name and arguments in
:mod:`meshparam.backends.numpy_backend`. The sources are read with :mod:`importlib.resources` and
built by :mod:`meshparam.backends.opencl_backend`.
"""

#: The program files, in the order the OpenCL backend knows them.
SOURCES = ("triangle.cl", "tetrahedron.cl", "gather.cl")
HEADERS = ("common.h",)
