#!/bin/sh
# Build the peer solvers of benchmarks/bench_peers.py (issue 18).
#
#   benchmarks/peers/build.sh [--deps]
#
# --deps (root, Debian bookworm): apt-get install libceres-dev (Ceres 2.1, SuiteSparse) and
#        pip install symforce gtsam into the active Python environment first.
# Then configures and builds ceres_g2o into benchmarks/peers/build/ (one compile job; set
# JOBS to change). Benchmark-only dependencies: they are not jaxsam's.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
if [ "${1:-}" = "--deps" ]; then
  apt-get update
  apt-get install -y libceres-dev cmake g++
  python -m pip install symforce gtsam
fi
mkdir -p "$here/build"
cmake -S "$here" -B "$here/build" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$here/build" -j "${JOBS:-1}"
echo "built $here/build/ceres_g2o"
