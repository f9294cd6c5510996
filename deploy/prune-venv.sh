#!/bin/sh
# Removes from the runtime venv what the agent runtime never loads (Dockerfile, stage deps):
#
#   deploy/prune-venv.sh /opt/venv
#
# Measured in the amd64 image before pruning (BENCHMARKS.md "Images"): casadi 277 MB, of which the
# runtime needs _casadi.so, libcasadi.so.3.7 and the Python files (about 21 MB). The rest are the
# solver plugins (IPOPT, HiGHS, Bonmin, OpenBLAS, ...), loaded only by nlpsol/qpsol/conic, which dmpc
# never calls, their headers, and the wheel's copies of each library under its other sonames. Also
# gone: onnxruntime's Python tools (transformers, quantization: training-side helpers), numpy's test
# suites, pip and setuptools (nothing is installed at run time). The image's build runs dmpc after
# this (kernel warm-up, `dmpc codecs`), so a removed file that is needed fails the build.
set -eu
venv="${1:?usage: prune-venv.sh VENV}"
site=$(echo "$venv"/lib/python3*/site-packages)
[ -d "$site/casadi" ] || { echo "prune-venv.sh: no casadi in $site" >&2; exit 1; }

# casadi: keep the Python files, the extension module and the one core library it links.
# (libcasadi.so.[0-9]* is its soname copy, libcasadi.so.3.7 in casadi 3.8.)
find "$site/casadi" -mindepth 1 -maxdepth 1 ! -name '*.py' ! -name '*.pyi' ! -name py.typed ! -name tools \
    ! -name '_casadi.so' ! -name 'libcasadi.so.[0-9]*' -exec rm -rf {} +
rm -rf "$site/onnxruntime/transformers" "$site/onnxruntime/quantization" "$site/onnxruntime/tools"
find "$site/numpy" -type d -name tests -prune -exec rm -rf {} +
"$venv/bin/python" -m pip uninstall -y -q pip setuptools >/dev/null 2>&1 || true
find "$venv" -name __pycache__ -prune -exec rm -rf {} +
du -sh "$venv" >&2
