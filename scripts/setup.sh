#!/usr/bin/env bash
# Install what is missing for meshparam on Debian 12 (run as root), then the package itself
# into ./.venv. Safe to run again: it skips what is already there.
#
#   Debian packages: libsuitesparse-dev (CHOLMOD, for scikit-sparse), libopenblas0-pthread
#                    (a fast BLAS for CHOLMOD's supernodal factorization), gcc and the Python
#                    headers (scikit-sparse 0.4.16 builds from source), python3-venv.
#   Python:          pip install -e ".[full,test,cholmod]" into .venv (see pyproject.toml);
#                    PoCL, the CPU OpenCL runtime of the OpenCL backend (pocl-binary-distribution,
#                    PoCL 3.0, a 58 MB wheel that plugs into the PyPI pyopencl wheel; no root).
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
need=()
for pkg in libsuitesparse-dev libopenblas0-pthread gcc; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
"$PY" -c 'import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
    || need+=(python3-dev)
"$PY" -m venv --help >/dev/null 2>&1 || need+=(python3-venv)
if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${need[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq "${need[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv" >&2
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
echo "setup: installing meshparam and its dependencies into .venv" >&2
.venv/bin/python -m pip install -q -e ".[full,test,cholmod]"
.venv/bin/python -c "import meshparam, sksparse.cholmod; print('setup: meshparam', meshparam.__version__, 'ready (CHOLMOD available)')" >&2
# PoCL: a CPU OpenCL device with float64 for meshparam.backends (pip skips it when present)
.venv/bin/python -m pip install -q "pocl-binary-distribution>=3.0"
.venv/bin/python - >&2 <<'PY' || echo "setup: warning: no OpenCL device with float64; the OpenCL backend will be unavailable" >&2
import pyopencl as cl
devices = [d for p in cl.get_platforms() for d in p.get_devices() if "cl_khr_fp64" in d.extensions]
assert devices
print("setup: OpenCL device", devices[0].name.strip(), "(" + devices[0].platform.version.strip() + "), float64")
PY
