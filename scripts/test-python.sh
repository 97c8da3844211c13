#!/usr/bin/env bash
# The Python package's tests (client/python): installs it with its test extras into a virtual
# environment kept outside the clone (${GRL_VENV:-$HOME/.cache/grl-venv}, created if missing;
# from nothing this downloads torch and the CUDA libraries PyPI's Linux torch wheel depends on,
# ~2.5 minutes here) and builds its Rust extension, makes sure a grl-server binary exists, and
# runs pytest against it (the tests start the server themselves on ephemeral loopback ports);
# tm-emulator is built beside it for tests/test_tm_driver.py.
# Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${GRL_VENV:-$HOME/.cache/grl-venv}"
if [ ! -x "$venv/bin/python" ]; then
  echo "== creating $venv"
  python3 -m venv "$venv"
fi
# The package's build backend is maturin: the install compiles the extension grl_client._native
# (client/python/native, PyO3) with cargo, into its own target directory next to the
# workspace's (kept outside the clone in CI), so a warm run recompiles nothing: maturin's build
# differs from the workspace build in features and PYO3_BUILD_EXTENSION_MODULE, and sharing one
# directory would rebuild PyO3 on every switch. maturin is installed into the venv and used
# without build isolation (no fresh build environment per run).
ext_target="${GRL_PY_TARGET_DIR:-${CARGO_TARGET_DIR:-$PWD/target}/python-ext}"
echo "== pip install -e client/python[test] (extension target dir $ext_target)"
start=$(date +%s)
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "maturin>=1.9.4,<2"
# (maturin's build hook runs the `maturin` command: the venv's bin goes first on PATH.)
PATH="$venv/bin:$PATH" CARGO_TARGET_DIR="$ext_target" "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
  --no-build-isolation -e "client/python[test]"
echo "   ($(( $(date +%s) - start )) s)"

if [ -z "${GRL_SERVER_BIN:-}" ]; then
  export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}"
  # tm-emulator too: tests/test_tm_driver.py takes it from beside the server.
  echo "== cargo build -p grl-server --bin grl-server -p grl-robot-bridge --bin tm-emulator --profile test"
  cargo build -p grl-server --bin grl-server -p grl-robot-bridge --bin tm-emulator --profile test --locked
  export GRL_SERVER_BIN="$CARGO_TARGET_DIR/debug/grl-server"
fi
if [ -z "${GRL_ROS2_CDR_BIN:-}" ]; then
  export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}"
  # tests/test_ros2_wire.py checks grl-ros2's CDR and type hashes with rosbags through it.
  echo "== cargo build -p grl-ros2 --example ros2-cdr --profile test"
  cargo build -p grl-ros2 --example ros2-cdr --profile test --locked
  export GRL_ROS2_CDR_BIN="$CARGO_TARGET_DIR/debug/examples/ros2-cdr"
fi

echo "== pytest (client/python, server $GRL_SERVER_BIN)"
cd client/python
# One BLAS / torch thread: the machine's cores are shared with the server under test.
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
exec "$venv/bin/python" -m pytest -q -p no:cacheprovider "$@"
