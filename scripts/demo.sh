#!/usr/bin/env bash
# The embedded default, no hardware: `matchingd demo` runs the daemon on the simulated robot and
# cameras (a demo, then an episode in a new layout), then a small MatchingEngine dataset is
# generated and one of its trajectories drawn as a PNG.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/require-toolchain.sh
require_toolchain
out="${1:-out/demo}"
cargo build --release --locked -p matchingd
./target/release/matchingd demo --out "$out"
./target/release/matchingd dataset generate --sets 4 --out "$out/dataset" --seed 1
./target/release/matchingd dataset inspect "$out/dataset/set-0000000.mcap" --png "$out/set-0000000.png"
echo "open $out/set-0000000.png to see the first trajectory"
