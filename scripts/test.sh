#!/usr/bin/env bash
# The README's test command. Sets up everything it needs (the pinned venv, the wheel), then runs:
#   1. the Rust tests (DSL, lowering through the embedded interpreter, the CLI binary),
#   2. the Python tests of the abi3 wheel in the project's Python 3.11 venv,
#   3. the same wheel in a fresh Python 3.12 venv (scripts/test-wheel-py312.sh).
source "$(dirname "$0")/env.sh"
echo "== Rust tests"
cargo test --workspace --exclude afro-py
echo "== Python tests (wheel, Python 3.11)"
"$ROOT/scripts/install-wheel.sh"
"$AFRO_PY" -m pytest "$ROOT/tests/python" -q -p no:cacheprovider
echo "== The wheel under Python 3.12"
"$ROOT/scripts/test-wheel-py312.sh"
