"""OpenCL C sources of meshparam (installed as ``meshparam.kernels``); see issue 4."""
