#!/usr/bin/env bash
# Runs every check and test of the project from a fresh clone: formatting, clippy (warnings are
# errors), the whole workspace's tests, then the Python package's tests. Cargo and pip fetch
# everything they need. Prints the time of each stage and a total at the end.
#
# One build for clippy and tests: instead of `cargo clippy` (a check build of every dependency)
# followed by `cargo test` (a second, full build of every dependency), the test build itself runs
# the workspace's crates through clippy-driver (RUSTC_WORKSPACE_WRAPPER, which is what
# `cargo clippy` does too) with warnings as errors. Dependencies are compiled once; lints are the
# same as `cargo clippy --workspace --all-targets -- -D warnings`. Set GRL_SEPARATE_CLIPPY=1 to
# run the classic two commands instead.
set -euo pipefail
cd "$(dirname "$0")/.."

t0=$SECONDS
stage_start=$SECONDS
timings=()
stage() { # stage NAME: closes the previous stage's clock and starts a new one
  local now=$SECONDS
  if [[ -n ${stage_name:-} ]]; then timings+=("$(printf '%-44s %5d s' "$stage_name" $((now - stage_start)))"); fi
  stage_name=$1 stage_start=$now
  if [[ -n $1 ]]; then echo "== $1"; fi
}
report_timings() {
  stage ""
  echo "== stage times"
  printf '   %s\n' "${timings[@]}"
  printf '   %-44s %5d s\n' "total" $((SECONDS - t0))
}

# Python tools used by the Rust tests (the MCAP reader that checks recordings decode outside
# Rust), in a virtual environment kept outside the clone.
venv="${GRL_VENV:-$HOME/.cache/grl-venv}"
stage "python venv + test tools ($venv)"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r scripts/requirements-test.txt
export GRL_PYTHON="$venv/bin/python"

stage "cargo fmt --check"
cargo fmt --all -- --check

log="$(mktemp)"
trap 'rm -f "$log"' EXIT
if [[ ${GRL_SEPARATE_CLIPPY:-0} == 1 ]]; then
  stage "cargo clippy -D warnings"
  cargo clippy --workspace --all-targets --locked -- -D warnings
  stage "cargo test (build)"
  cargo test --workspace --all-targets --profile test --locked --no-run
else
  clippy_driver="$(rustup which clippy-driver 2>/dev/null || command -v clippy-driver)"
  export RUSTC_WORKSPACE_WRAPPER="$clippy_driver"
  # cargo-clippy hands its lint flags to clippy-driver this way.
  export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
  stage "cargo test build, linted by clippy -D warnings"
  # --timings: $CARGO_TARGET_DIR/cargo-timings/cargo-timing.html shows where a slow build went.
  cargo test --workspace --all-targets --profile test --locked --no-run --timings
fi
# The light client stays light: a robot bridge or a simulator links it without the server.
stage "grl-client dependency tree (default features)"
# Counted as distinct crates (a tree's line count grows with every extra edge to a crate that is
# already there).
tree="$(cargo tree -p grl-client --edges normal --locked)"
crates=$(cargo tree -p grl-client --edges normal --locked --prefix none | sed 's/ (\*)$//' | sort -u | wc -l)
echo "   $crates crates (limit 70)"
if (( crates > 70 )) || printf '%s\n' "$tree" | grep -Eq '(^|[ │├└─])(rerun|mcap|plotters|clap|grl-server) v'; then
  echo "grl-client pulls too much:" >&2; printf '%s\n' "$tree" >&2; exit 1
fi
# The light client compiles alone, with its default features (checked, and linted, without
# building it for real; not in the test profile, which would bring in the dev-dependencies and
# with them every feature). Check mode compiles its dependencies again (~3.5 min cold).
stage "cargo check: grl-client alone"
cargo check -p grl-client --lib --locked
# The server without its default features (no Zenoh, no Rerun): another ~5.5 min of a cold run,
# so only with GRL_FULL_CHECKS=1 (run it when touching `#[cfg(feature = ...)]` code).
if [[ ${GRL_FULL_CHECKS:-0} == 1 ]]; then
  stage "cargo check: grl-server without default features"
  cargo check -p grl-server --no-default-features --lib --bins --locked
fi

stage "cargo test (run)"
cargo test --workspace --profile test --locked -- --skip fuzz:: 2>&1 | tee "$log"
# The fuzz targets (proptest; GRL_FUZZ_CASES cases in all, default 20 000) on their own, with
# their output, so that each prints its case count here.
stage "fuzz targets (property tests)"
cargo test --workspace --profile test --locked --test integration -- fuzz:: --nocapture 2>&1 | tee -a "$log" |
  awk 'match($0, /fuzz [a-z_]+: [0-9]+ cases.*/) { print "   " substr($0, RSTART, RLENGTH) }
       /panicked/ || /^test result: FAILED/ { print "   " $0 }'
# One closing line for the whole run (cargo prints one per test binary, the last often a doc-test
# binary with no tests).
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "workspace: %d passed, %d failed\n", p, f }' "$log"

# The Python package (client/python): gRPC/Zenoh client, Gymnasium wrappers, Bingham policy,
# SB3 training smoke tests, against the grl-server binary the workspace test build just made
# (building it alone would recompile shared dependencies with other features).
target_dir="${CARGO_TARGET_DIR:-$PWD/target}"
export GRL_SERVER_BIN="${GRL_SERVER_BIN:-$target_dir/debug/grl-server}"
stage "Python package tests"
bash scripts/test-python.sh

# The README's main job as a newcomer runs it: grl-experiments alone, without the Rerun
# dashboard (its own feature set, so this also proves that build compiles and passes clippy),
# the quick study into a temporary directory.
stage "README main job: reproduce --quick (no dashboard build)"
quick="$(mktemp -d)"
cargo run --profile test --locked -p grl-experiments -- reproduce --quick --out "$quick" > "$quick.log" 2>&1 ||
  { tail -n 40 "$quick.log" >&2; exit 1; }
tail -n 1 "$quick.log" | sed 's/^/   /'
test -s "$quick/results.md" && test "$(find "$quick" -name '*.csv' | wc -l)" -ge 20
rm -rf "$quick" "$quick.log"
mkdir -p "$quick"
# In this build (and only here) a dashboard is refused with how to build one: asked of the binary
# just built (compiling this feature set's test binary too would add minutes to a cold run;
# the same refusal is the unit test `connect::a_dashboard_needs_a_build_with_the_dashboard`).
refused="$("$target_dir/debug/grl" run --task wahba-quat --size 2 --method grl --learner cmaes --seeds 1 \
  --rollouts 10 --out "$quick" --dashboard spawn 2>&1)" && { echo "a build without the dashboard started one" >&2; exit 1; }
grep -q -- '--features dashboard' <<<"$refused" || { printf '%s\n' "$refused" >&2; exit 1; }
echo "   without the dashboard feature, --dashboard spawn is refused with how to build one"
rm -rf "$quick"
report_timings
