#!/usr/bin/env bash
# The test command of the README: format check, clippy with warnings denied, the Rust tests, the
# docs, the Python client's tests against the daemon, and the Debian package's check. Needs a Rust
# toolchain (rustup, with rustfmt and clippy) and python3 with venv; installs cargo-nextest,
# cargo-deb, lintian, the Python client's venv and Mesa's EGL when they are missing.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/require-toolchain.sh
. scripts/python-env.sh
require_toolchain
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# CI builds once from nothing: incremental caches would only take disk (several GB beside the
# 5.3 GB of a clean build without them; a CI run failed for want of it).
if [ -n "${CI:-}" ]; then
  export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
fi
target_parent="${CARGO_TARGET_DIR:-$PWD}"
mkdir -p "$target_parent"
free_gib=$(df -Pk "$target_parent" | awk 'NR == 2 { print int($4 / 1048576) }')
if [ "${free_gib:-0}" -lt 12 ]; then
  echo "warning: ${free_gib} GiB free under $target_parent; a clean test build needs about 12 GiB" >&2
fi
if ! cargo nextest --version >/dev/null 2>&1; then
  echo "installing cargo-nextest (cargo install --locked cargo-nextest)"
  cargo install --locked cargo-nextest
fi
# The wgpu forward test runs on Mesa's software Vulkan when there is no GPU; it skips (with a
# message) when no Vulkan driver exists at all.
if ! ls /usr/share/vulkan/icd.d/lvp_icd.*.json >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
  sudo=""
  [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && sudo="sudo -n"
  echo "installing Mesa's software Vulkan for the wgpu test (apt-get install mesa-vulkan-drivers)"
  $sudo apt-get install -y -q mesa-vulkan-drivers >/dev/null 2>&1 \
    || echo "could not install mesa-vulkan-drivers: the wgpu test will skip (sudo apt-get install mesa-vulkan-drivers)"
fi
echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== cargo nextest run"
cargo nextest run --workspace --locked --no-fail-fast
echo "== doc tests"
cargo test --workspace --doc --locked
echo "== cargo doc"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --locked
echo "== Python client (pytest, against target/debug/matchingd)"
python_env
cargo build -q -p matchingd --locked
target_dir="$(cargo metadata --format-version 1 --no-deps | "$PY" -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
"$PY" -m mypy --ignore-missing-imports clients/python/matching_client
MATCHINGD="$target_dir/debug/matchingd" NO_COLOR=1 "$PY" -m pytest -q clients/python/tests
echo "== Debian package (scripts/package.sh --debug: lintian, install, run, remove, purge)"
bash scripts/package.sh --debug
