# Sourced by the scripts: stops with the exact install steps when the toolchain is missing.
require_toolchain() {
  local missing=()
  command -v cargo >/dev/null 2>&1 || missing+=("a Rust toolchain: curl --proto '=https' -sSf https://sh.rustup.rs | sh -s -- -y --profile default && . \"\$HOME/.cargo/env\"")
  command -v cc >/dev/null 2>&1 || missing+=("a C compiler (zstd is built from source): sudo apt-get install -y build-essential")
  if [ ${#missing[@]} -gt 0 ]; then
    echo "matchingd needs:" >&2
    printf '  - %s\n' "${missing[@]}" >&2
    exit 1
  fi
}
