#!/usr/bin/env bash
# The GPU campaign's next task: the first task of CONFIG (the paper's order) with no folder under RESULTS.
#   scripts/campaign-next.sh [RESULTS=docs/results] [CONFIG=configs/paper.toml]   (prints nothing when all are done)
set -euo pipefail
python3 - "${1:-docs/results}" "${2:-configs/paper.toml}" <<'PY'
import os, sys, tomllib
results, config = sys.argv[1:]
with open(config, "rb") as f:
    tasks = tomllib.load(f)["tasks"]
print(next((t for t in tasks if not os.path.isdir(os.path.join(results, t))), ""))
PY
