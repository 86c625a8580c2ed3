#!/usr/bin/env bash
# Installs the Python client with pip into a folder of the build tree (as a user would install
# it, but offline: Debian's setuptools and wheel, no build isolation) and runs its pytest suite
# against the installed package and a real revisitd.
# Usage: client/python/run_tests.sh BUILD_DIR   (exit 77 = skipped: no python3-pytest or pip)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
build="$(cd "${1:?usage: $0 BUILD_DIR}" && pwd)"
py=/usr/bin/python3
for m in pytest pip setuptools wheel; do "$py" -c "import $m" 2>/dev/null || { echo "python client tests skipped: need python3-pytest, python3-pip, python3-wheel"; exit 77; }; done
target="$build/python-client"
rm -rf "$target"
"$py" -m pip install --quiet --no-build-isolation --no-deps --no-index --target "$target" "$here" 2>&1 | grep -v "Running pip as the 'root' user" || true
test -f "$target/revisit/__init__.py"
export PYTHONPATH="$target" REVISITD="$build/server/revisitd" REVISIT_REQUIRE_SERVER=1
cd "$here"
"$py" -m pytest -q -p no:cacheprovider tests
