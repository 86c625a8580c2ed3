#!/usr/bin/env bash
# The install recipe of README.md and client/python/README.md, run exactly as written: the one
# line that starts with `python3 -m venv` is taken from each README (they must be the same), and
# run in a temporary folder holding a copy of client/python (pip builds in the source folder),
# with Debian's python3 first on PATH, no package index reachable and no local wheel folder: as
# on an offline Debian 12. Then the installed package is imported from the environment.
# Usage: client/python/recipe_test.sh   (exit 77 = skipped: no python3-venv/pip/setuptools/wheel)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
export PATH="/usr/bin:$PATH"  # Debian's python3 (a pyenv or conda one may shadow it)
for m in venv ensurepip pip setuptools wheel; do
  python3 -c "import $m" 2>/dev/null || { echo "recipe test skipped: need python3-venv, python3-pip, python3-setuptools, python3-wheel"; exit 77; }
done
recipe="$(grep -m1 '^python3 -m venv ' "$root/README.md")" || { echo "FAIL: README.md has no 'python3 -m venv' line" >&2; exit 1; }
sub="$(grep -m1 '^python3 -m venv ' "$here/README.md")" || { echo "FAIL: client/python/README.md has no recipe" >&2; exit 1; }
[ "$recipe" = "$sub" ] || { printf 'FAIL: the READMEs differ:\n  %s\n  %s\n' "$recipe" "$sub" >&2; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/client"
cp -r "$here" "$tmp/client/python"
rm -rf "$tmp/client/python/build" "$tmp/client/python/"*.egg-info
cd "$tmp"
# Offline: any download attempt fails at once (port 9 of loopback is closed).
unset PIP_FIND_LINKS PIP_INDEX_URL PIP_EXTRA_INDEX_URL PIP_NO_INDEX
export PIP_INDEX_URL=http://127.0.0.1:9/simple PIP_RETRIES=0 PIP_DEFAULT_TIMEOUT=5 PIP_CONFIG_FILE=/dev/null
echo "+ $recipe"
bash -euo pipefail -c "$recipe"
v/bin/python -c 'import revisit, sys; assert revisit.__file__.startswith(sys.prefix), revisit.__file__; revisit.Client; print("installed", revisit.__file__)'
echo "recipe test passed"
