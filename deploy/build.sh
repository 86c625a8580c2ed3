#!/usr/bin/env bash
# Installs the system packages (deploy/setup.sh) and builds everything into build/.
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release
cmake --build build -j"$(nproc)"
