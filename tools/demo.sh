#!/usr/bin/env bash
# The demo: sets up what is missing, then runs the pipeline on the bundled sample
# (images/ and poses/poses.txt) into images-armcal/.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
cargo run --release --locked --bin armcal -- run images poses/poses.txt "$@"
