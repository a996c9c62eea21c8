#!/usr/bin/env bash
# Installs what armcal needs and a fresh Debian machine lacks: the Debian packages of OpenCV
# and clang (the opencv crate's bindings are generated with libclang), then the Rust crates.
# With --tests, also Debian's chromium (the report test renders the HTML report headless).
# With --bench, also COLMAP's Python bindings (pycolmap, in target/bench-venv) for the
# benchmarks' SfM peer.
set -euo pipefail
cd "$(dirname "$0")/.."

packages=(libopencv-dev clang libclang-dev pkg-config)
[ "${1:-}" = "--tests" ] && packages+=(chromium)
missing=()
for pkg in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "armcal setup: installing Debian packages: ${missing[*]}" >&2
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "armcal setup: no Rust toolchain found; install one with rustup (https://rustup.rs), then rerun" >&2
  exit 2
fi
cargo fetch --locked -q
if [ "${1:-}" = "--bench" ] && [ ! -x target/bench-venv/bin/python ]; then
  dpkg-query -W -f='${Status}' python3-venv 2>/dev/null | grep -q "install ok installed" || {
    sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-venv >/dev/null
  }
  echo "armcal setup: installing pycolmap (the benchmarks' SfM peer) in target/bench-venv" >&2
  python3 -m venv target/bench-venv
  target/bench-venv/bin/pip install -q pycolmap numpy
fi
