#!/usr/bin/env bash
# The tests: sets up what is missing, then runs every test in release mode (the numerical
# tests are slow without optimisation). Tests that need ../shared/data say so and skip where
# it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --tests
cargo test --release --locked "$@"
