#!/usr/bin/env bash
# The quickstart as a benchmark: runs configs/quickstart.toml from nothing (demos included) into a fresh
# directory and prints its success and stage times from the report, with the whole command's wall time.
#   scripts/bench-quickstart.sh [OUT] [-s KEY=VALUE ...]     (OUT default: runs/bench-quickstart, emptied first)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/bench-quickstart}
shift || true
afro=${AFRO:-target/release/afro}
[ -x "$afro" ] || cargo build --release
rm -rf "$out"
start=$(date +%s)
"$afro" run configs/quickstart.toml -s "out=\"$out\"" "$@" --quiet
wall=$(( $(date +%s) - start ))
echo
echo "# configs/quickstart.toml on $(nproc) CPU cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), $(date -u +%F)"
sed -n '/^## Runs/,/^## Features/p' "$out/report/report.md" | sed '$d'
echo "Whole command: ${wall} s (the stage times above exclude process start-up, probes and the report)."
