#!/usr/bin/env bash
# The test command of the README: format check, clippy with warnings denied, the tests, the docs.
# Needs a Rust toolchain (rustup, with rustfmt and clippy) and cargo-nextest; installs nextest if
# it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/require-toolchain.sh
require_toolchain
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
if ! cargo nextest --version >/dev/null 2>&1; then
  echo "installing cargo-nextest (cargo install --locked cargo-nextest)"
  cargo install --locked cargo-nextest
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
