#!/usr/bin/env bash
# Commits-ready import of what a GPU protocol run returned (`device-gpu.sh protocol-wait`'s runs.tgz): each
# task's small files (summaries, evaluations, metrics gzipped, probes, the pretrained encoder; no checkpoints) into docs/results/<task>/, the
# run's logs into docs/results/<task>/logs/, then the report over all tasks (docs/results/report.md). A later
# seed of a filed task is filed beside the earlier ones (its logs into logs-seedN/).
#   scripts/gpu-results.sh FILES_AT/runs.tgz "H100, 2026-12-20"
set -euo pipefail
tgz=$1 machine=${2:?say which machine and date the run came from}
docs=${DOCS:-docs/results} afro=${AFRO:-target/release/afro}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
tar -C "$tmp" -xzf "$tgz"
mkdir -p "$docs"
# The logs and run.toml at the archive's root are the last protocol's, whose task its run.toml names; a task of
# an earlier protocol on the same machine comes along too: it is filed (without logs) only where docs has none,
# so that an earlier import with its own logs is not overwritten.
protocol_task=$(grep -m1 '^tasks = ' "$tmp/run.toml" 2>/dev/null | grep -o '"[a-z0-9-]*"' | head -1 | tr -d '"')
found=$(for sum in "$tmp"/*/*/seed*/summary.json; do
  if [ -f "$sum" ]; then basename "$(dirname "$(dirname "$(dirname "$sum")")")"; fi
done | sort -u)
[ -n "$found" ] || { echo "no finished run in $tgz" >&2; exit 1; }
# A protocol that stopped before its report run has no run.toml: a single task is then its task.
if [ -z "$protocol_task" ] && [ "$(echo "$found" | wc -l)" -eq 1 ]; then protocol_task=$found; fi
# A task folder's METHOD/seedN folders, one a line (none for a folder that is not there).
seed_folders() { (cd "$1" 2>/dev/null && find . -mindepth 2 -maxdepth 2 -type d -name 'seed*' | sed 's|^\./||' | sort -u); }
for task in $found; do
  if [ "$task" != "$protocol_task" ] && [ -d "$docs/$task" ]; then
    echo "$task: kept as filed before (this archive's logs are $protocol_task's)"; continue
  fi
  # What of a task filed before an archive replaces: the (method, seed) folders it holds. A later seed
  # (`protocol-start TASK -s 'seeds=[1]'`) goes beside the filed seeds, its logs, run.toml and machine under names
  # of its seeds; a protocol that ran in pieces (DP3 on one machine, AFRO's resumed pretraining and policy on the
  # next: device-protocol.sh's DP3=0) adds its methods beside those filed with the same seed, under names of its
  # methods.
  pairs=$(seed_folders "$tmp/$task")
  # A pretraining the archive holds unfinished (no encoder: a first piece's, stopped at PRETRAIN_SECONDS) does
  # not replace one filed finished.
  for p in $pairs; do
    case $p in pretrain-*)
      if [ ! -f "$tmp/$task/$p/encoder.safetensors" ] && [ -f "$docs/$task/$p/encoder.safetensors" ]; then
        rm -rf "${tmp:?}/$task/$p" && echo "$task: $p kept as filed (finished; the archive's is not)"
      fi ;;
    esac
  done
  pairs=$(seed_folders "$tmp/$task")
  seeds=$(echo "$pairs" | sed 's|.*/||' | sort -u)
  # (grep -F takes each line of a list as a pattern.)
  others=$(seed_folders "$docs/$task" | grep -vxF "$pairs" || true)
  # A folder of one of the archive's seeds.
  of_seeds="/($(echo $seeds | tr ' ' '|'))\$"
  beside=$(echo "$others" | grep -E "$of_seeds" || true)
  sfx=
  if [ -z "$others" ]; then
    rm -rf "${docs:?}/$task" && mkdir -p "$docs/$task"
  else
    if [ -n "$beside" ]; then
      sfx=-$(echo "$pairs" | sed 's|/.*||' | { grep -v '^pretrain-' || true; } | sort -u | tr '\n' '-' | sed 's/-$//')
      # Beside other seeds too, the seed goes in the names (a second seed's second piece is not the first's).
      if echo "$others" | grep -vqE "$of_seeds"; then sfx=$sfx-$(echo $seeds | tr ' ' '-'); fi
      echo "$task: $(echo $pairs) beside $(echo $beside) filed before"
    else
      sfx=-$(echo $seeds | tr ' ' '-')
      echo "$task: $(echo $seeds) beside $(echo $(echo "$others" | sed 's|.*/||' | sort -u)) filed before"
    fi
    for p in $pairs; do rm -rf "${docs:?}/$task/$p"; done
  fi
  (cd "$tmp" && find "$task" \( -name summary.json -o -name probes.json -o -name eval.jsonl -o -name metrics.jsonl \
    -o -name config.toml -o -name encoder.safetensors \) -print0 | tar --null -cf - -T -) | (cd "$docs" && tar -xf -)
  # Training logs are filed gzipped (afro report reads metrics.jsonl.gz): every filed byte travels with each
  # later GPU call, and a pretraining's per-step log is half a megabyte of text.
  find "$docs/$task" -name metrics.jsonl -exec gzip -9nf {} +
  if [ "$task" = "$protocol_task" ]; then
    # The DDIM updates compared on the same policies (`SAMPLERS=N protocol-start`), where the run made them.
    if [ -d "$tmp/samplers-$task" ]; then rm -rf "$docs/$task/samplers$sfx" && cp -r "$tmp/samplers-$task" "$docs/$task/samplers$sfx"; fi
    rm -rf "$docs/$task/logs$sfx" && mkdir -p "$docs/$task/logs$sfx"
    cp "$tmp"/*.log "$tmp"/*.txt "$docs/$task/logs$sfx/" 2>/dev/null || true
    if [ -f "$tmp/run.toml" ]; then cp "$tmp/run.toml" "$docs/$task/run$sfx.toml"; fi
  fi
  echo "$machine" > "$docs/$task/machine$sfx.txt"
  echo "$task: $(find "$docs/$task" -name summary.json | wc -l) runs"
done
"$afro" report "$docs" --out "$docs" 2>&1 | tail -3
