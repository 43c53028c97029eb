# Sourced by the scripts: the project's venv (created by the afro binary on first use) and its tools.
# Prints nothing; sets AFRO_PY (the venv's python) after making sure the venv exists.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export PYO3_PYTHON=${PYO3_PYTHON:-$(command -v python3.11 || command -v python3)}
cd "$ROOT"
cargo build --quiet --bin afro
# `afro doctor` creates the venv from python/requirements.lock on first use (with a progress bar).
VENV=$("$ROOT/target/debug/afro" env-path)
if [ ! -f "$VENV/.afro-ready" ]; then "$ROOT/target/debug/afro" doctor >/dev/null; fi
export AFRO_PY="$VENV/bin/python"
