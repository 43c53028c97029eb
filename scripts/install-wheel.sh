#!/usr/bin/env bash
# Builds the abi3 wheel with maturin and installs it into the project's venv (for the Python tests).
source "$(dirname "$0")/env.sh"
rm -rf "$ROOT/target/wheels"
(cd "$ROOT/python" && "$AFRO_PY" -m maturin build --release --quiet -o "$ROOT/target/wheels")
"$AFRO_PY" -m pip install --quiet --no-deps --force-reinstall "$ROOT"/target/wheels/afro-*.whl
