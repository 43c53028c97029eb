#!/usr/bin/env bash
# The GPU campaign's next task: the first task of CONFIG (the paper's order) with no folder under RESULTS and not
# named in CLAIMED (a file of task names, one per line: those a protocol already started on this machine, so that
# a second `protocol-start next` beside the first takes the task after it).
#   scripts/campaign-next.sh [RESULTS=docs/results] [CONFIG=configs/paper.toml] [CLAIMED]   (prints nothing when all are done)
set -euo pipefail
python3 - "${1:-docs/results}" "${2:-configs/paper.toml}" "${3:-}" <<'PY'
import os, sys, tomllib
results, config, claimed_file = sys.argv[1:]
with open(config, "rb") as f:
    tasks = tomllib.load(f)["tasks"]
claimed = set()
if claimed_file and os.path.exists(claimed_file):
    with open(claimed_file) as f:
        claimed = {line.strip() for line in f if line.strip()}
print(next((t for t in tasks if t not in claimed and not os.path.isdir(os.path.join(results, t))), ""))
PY
