#!/usr/bin/env bash
# Commits-ready import of what a GPU protocol run returned (`device-gpu.sh protocol-wait`'s runs.tgz): each
# task's small files (summaries, evaluations, metrics, probes, the pretrained encoder; no checkpoints) into docs/results/<task>/, the
# run's logs into docs/results/<task>/logs/, then the report over all tasks (docs/results/report.md).
#   scripts/gpu-results.sh FILES_AT/runs.tgz "H100, 2026-12-20"
set -euo pipefail
tgz=$1 machine=${2:?say which machine and date the run came from}
docs=${DOCS:-docs/results} afro=${AFRO:-target/release/afro}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
tar -C "$tmp" -xzf "$tgz"
mkdir -p "$docs"
for sum in "$tmp"/*/*/seed*/summary.json; do
  [ -f "$sum" ] || { echo "no finished run in $tgz" >&2; exit 1; }
  task=$(basename "$(dirname "$(dirname "$(dirname "$sum")")")")
  echo "$task"
done | sort -u | while read -r task; do
  rm -rf "${docs:?}/$task" && mkdir -p "$docs/$task/logs"
  (cd "$tmp" && find "$task" \( -name summary.json -o -name probes.json -o -name eval.jsonl -o -name metrics.jsonl \
    -o -name config.toml -o -name encoder.safetensors \) -print0 | tar --null -cf - -T -) | (cd "$docs" && tar -xf -)
  cp "$tmp"/*.log "$tmp"/*.txt "$docs/$task/logs/" 2>/dev/null || true
  [ -f "$tmp/run.toml" ] && cp "$tmp/run.toml" "$docs/$task/run.toml"
  echo "$machine" > "$docs/$task/machine.txt"
  echo "$task: $(find "$docs/$task" -name summary.json | wc -l) runs"
done
"$afro" report "$docs" --out "$docs" 2>&1 | tail -3
