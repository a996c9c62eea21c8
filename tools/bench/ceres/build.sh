#!/usr/bin/env bash
# Builds the Ceres peer of `armcal-bench bundle` into target/ceres_projective_ba, installing
# Debian's libceres-dev if it is missing. It is a benchmark tool, outside the crate's build.
set -euo pipefail
cd "$(dirname "$0")/../../.."
if ! dpkg-query -W -f='${Status}' libceres-dev 2>/dev/null | grep -q "install ok installed"; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq libceres-dev >/dev/null
fi
mkdir -p target
g++ -O3 -march=native -std=c++17 -I/usr/include/eigen3 tools/bench/ceres/projective_ba.cc -o target/ceres_projective_ba -lceres -lglog -lpthread
echo "built target/ceres_projective_ba"
