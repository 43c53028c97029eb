#!/usr/bin/env bash
# The abi3 wheel (built for >= 3.11) in a Python 3.12 venv with only jax/jaxlib/optax installed:
# `afro` and `python -m afro` run the same CLI, and the Python API lowers and runs a model.
source "$(dirname "$0")/env.sh"
find_py312() {
  local c
  for c in "$(pyenv root 2>/dev/null)"/versions/3.12*/bin/python3.12 python3.12; do
    if "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then echo "$c"; return; fi
  done
}
PY312=${PY312:-$(find_py312)}
if [ -z "$PY312" ] || [ ! -x "$PY312" ]; then
  echo "error: no Python 3.12 found (set PY312=/path/to/python3.12)" >&2
  exit 1
fi
WHEEL=$(ls "$ROOT"/target/wheels/afro-*.whl 2>/dev/null | head -1)
[ -n "$WHEEL" ] || "$ROOT/scripts/install-wheel.sh"
WHEEL=$(ls "$ROOT"/target/wheels/afro-*.whl | head -1)
VENV312="$(dirname "$("$ROOT/target/debug/afro" env-path)")/venv-py312-wheel-test"
if [ ! -x "$VENV312/bin/python" ]; then
  "$PY312" -m venv "$VENV312"
fi
pins=$(grep -E '^(jax|jaxlib|optax|numpy|ml_dtypes|opt_einsum|scipy|absl-py)==' "$ROOT/python/requirements.lock")
"$VENV312/bin/python" -m pip install --quiet --disable-pip-version-check $pins
"$VENV312/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall "$WHEEL"
cd "$ROOT"
"$VENV312/bin/python" --version
"$VENV312/bin/afro" doctor | grep -E "^python|backend"
"$VENV312/bin/python" -m afro compile configs/models/mlp.toml --emit stablehlo --output pred | grep -q "stablehlo.dot_general"
"$VENV312/bin/afro" fit --steps 50
"$VENV312/bin/python" - <<'PY'
import jax.numpy as jnp, afro
m = afro.Model("configs/models/mlp.toml", outputs=["pred"])
out = m.apply(m.init(0), {"x": jnp.ones((4, 3))})["pred"]
assert out.shape == (4, 10), out.shape
print("python 3.12 wheel: ok")
PY
