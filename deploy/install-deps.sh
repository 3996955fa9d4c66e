#!/usr/bin/env bash
# Installs everything surfgrind builds, tests and runs with, from Debian 12 packages.
# Safe to run again; uses sudo when not root.
set -euo pipefail
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
packages=(
  # toolchain
  build-essential cmake ninja-build pkg-config clang-format
  # libraries
  libeigen3-dev libspdlog-dev libfmt-dev libprotobuf-dev protobuf-compiler libembree-dev
  libtbb-dev libpng-dev libcli11-dev libfftw3-dev
  libocct-foundation-dev libocct-modeling-data-dev libocct-modeling-algorithms-dev
  libocct-data-exchange-dev
  # the daemon and the cell link
  libgrpc++-dev protobuf-compiler-grpc libsqlite3-dev libtomlplusplus-dev libmodbus-dev
  libsystemd-dev libssl-dev openssl
  # tests and benchmarks
  libgtest-dev libgmock-dev libbenchmark-dev
  # third-party readers used as independent peers by the end-to-end tests
  python3 python3-vtk9 python3-meshio python3-png python3-numpy
  python3-grpcio python3-grpc-tools python3-pymodbus python3-can python3-prometheus-client
  # pymodbus 3.0 imports serial_asyncio at every import (client and server), but Debian only
  # recommends it, and recommends are not installed here
  python3-serial-asyncio
)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
