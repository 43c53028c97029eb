#!/usr/bin/env bash
# The laptop-scale comparison (configs/laptop.toml), one task after another in the paper's order, each finished
# task's small files (summaries, evaluations, metrics, probes, features; no checkpoints) copied into
# docs/results-laptop/<task>/ and the report over all of them rewritten (docs/results-laptop/report.md). A task
# already there is skipped; an interrupted one resumes (afro run resumes). Meant for the background:
#   setsid nohup scripts/laptop-results.sh [TASK...] > runs/laptop.log 2>&1 &
# With no TASK, every task of the config. Extra `afro run` options go in LAPTOP_ARGS (e.g. '-s seeds=[0,1]').
set -euo pipefail
cfg=configs/laptop.toml runs=runs/laptop docs=docs/results-laptop
afro=${AFRO:-target/release/afro}
if [ $# -eq 0 ]; then
  # The config's task list, in its order.
  mapfile -t tasks < <(sed -n '/^tasks = \[/,/^\]/p' "$cfg" | grep -o '"[a-z-]*"' | tr -d '"')
else
  tasks=("$@")
fi
mkdir -p "$docs"
for task in "${tasks[@]}"; do
  if [ -f "$docs/$task/done" ]; then echo "$task: already in $docs"; continue; fi
  start=$(date +%s)
  set +e
  # shellcheck disable=SC2086
  "$afro" run "$cfg" -s "tasks=[\"$task\"]" ${LAPTOP_ARGS:-} --quiet 2>&1 | grep -v "^Module \|^Warp\|^warning: JAX"
  rc=${PIPESTATUS[0]}
  set -e
  # A failed task stops the sweep with nothing copied: rerunning the script resumes it.
  if [ "$rc" -ne 0 ]; then echo "$task: afro run failed (exit $rc), stopping"; exit 1; fi
  rm -rf "${docs:?}/$task"
  (cd "$runs" && find "$task" -path '*/seed*' \( -name summary.json -o -name probes.json -o -name features.safetensors \
      -o -name eval.jsonl -o -name metrics.jsonl -o \( -type l -name pretrain \) \) -print0 | tar --null -cf - -T -) | (cd "$docs" && tar -xf -)
  find "$docs/$task" -name metrics.jsonl -exec gzip -9nf {} +  # filed gzipped, as gpu-results.sh does
  cp "$runs/run.toml" "$docs/$task/run.toml"
  echo "$(( $(date +%s) - start )) s on $(nproc) cores, $(date -u +%F)" > "$docs/$task/done"
  "$afro" report "$docs" --out "$docs" 2>&1 | grep -v "^Module \|^Warp\|^warning: JAX" | tail -3
  echo "$task: $(cat "$docs/$task/done")"
done
