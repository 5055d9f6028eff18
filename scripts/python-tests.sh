#!/usr/bin/env bash
# The Python client's tests, inside the README's test command: makes the
# virtualenv .venv/ (ignored by git) when missing, installs clients/python with
# its test extras, and runs pytest against the Rust binaries in target/debug.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" || { echo "python-tests: python3 -m venv failed (need Python >= 3.9 with venv)" >&2; exit 1; }
fi
stamp="$venv/.ccqd-client-installed"
if [ ! -f "$stamp" ] || [ "$root/clients/python/pyproject.toml" -nt "$stamp" ]; then
  "$venv/bin/pip" install --quiet --disable-pip-version-check -e "$root/clients/python[test]"
  touch "$stamp"
fi
export CCQD_BIN_DIR="${CCQD_BIN_DIR:-$root/target/debug}"
cd "$root/clients/python"
exec "$venv/bin/python" -m pytest -q -p no:cacheprovider tests
