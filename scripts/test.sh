#!/usr/bin/env bash
# Runs every check and test of the project from a fresh clone: formatting, clippy (warnings are
# errors), and the whole workspace's tests. Cargo fetches every crate it needs.
set -euo pipefail
cd "$(dirname "$0")/.."

# Python tools used by the tests (the MCAP reader that checks recordings decode outside Rust),
# in a virtual environment kept outside the clone.
venv="${GRL_VENV:-$HOME/.cache/grl-venv}"
if [ ! -x "$venv/bin/python" ]; then
  echo "== creating $venv"
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r scripts/requirements-test.txt
export GRL_PYTHON="$venv/bin/python"

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== cargo test"
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
cargo test --workspace --profile test --locked 2>&1 | tee "$log"
# One closing line for the whole run (cargo prints one per test binary, the last often a doc-test
# binary with no tests).
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "workspace tests: %d passed, %d failed\n", p, f }' "$log"

# The Python package (client/python): gRPC/Zenoh client, Gymnasium wrappers, Bingham policy,
# SB3 training smoke tests, against a grl-server binary the tests start.
echo "== Python package tests"
bash scripts/test-python.sh
