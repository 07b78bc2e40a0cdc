#!/usr/bin/env bash
# The embedded default, no hardware: generate a small MatchingEngine dataset of simulated task sets
# (3 virtual RGB-D cameras, expert demos, ground-truth correspondences), print a summary of one set
# and draw one of its trajectories as a PNG.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/require-toolchain.sh
require_toolchain
out="${1:-out/demo}"
cargo build --release --locked -p matchingd
./target/release/matchingd dataset generate --sets 4 --out "$out/dataset" --seed 1
./target/release/matchingd dataset inspect "$out/dataset/set-0000000.mcap" --png "$out/set-0000000.png"
echo "open $out/set-0000000.png to see the first trajectory"
