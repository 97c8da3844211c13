#!/usr/bin/env bash
# Runs every check and test of the project from a fresh clone: formatting, clippy (warnings are
# errors), and the whole workspace's tests. Cargo fetches every crate it needs.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== cargo test"
cargo test --workspace --profile test --locked
