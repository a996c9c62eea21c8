#!/usr/bin/env bash
# The demo: sets up what is missing, runs the pipeline on the bundled sample (images/ and
# poses/poses.txt) into images-armcal/, then compares it with the sample's ground truth
# (poses/ground_truth.json) and writes the HTML report: images-armcal/report/report.html.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
cargo run --release --locked --bin armcal -- run images poses/poses.txt "$@"
cargo run --release --locked --bin armcal -- compare --work images-armcal
echo "report: $(pwd)/images-armcal/report/report.html"
