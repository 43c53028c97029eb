#!/usr/bin/env bash
# Files what `device-gpu.sh variants-start` + `protocol-wait` returned (runs.tgz: one out directory per variant,
# NAME/, with its log NAME.log and the variants file): each variant through gpu-results.sh into
# $DOCS/NAME/ (its own report), then one table over the variants (best / top-3 / top-5 success per method).
#   scripts/gpu-variants.sh FILES_AT/runs.tgz "NVIDIA H200, 2026-12-20" [DOCS=docs/results-variants/TASK]
set -euo pipefail
tgz=$1 machine=${2:?say which machine and date the run came from}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
tar -C "$tmp" -xzf "$tgz"
[ -f "$tmp/variants.txt" ] || { echo "$tgz holds no variants.txt: not a variants-start run" >&2; exit 1; }
names=$(grep -v '^#' "$tmp/variants.txt" | awk 'NF {print $1}')
task=$(for n in $names; do ls "$tmp/$n" 2>/dev/null || true; done | grep -v '^demos$\|^report$\|\.toml$' | sort -u | head -1)
docs=${DOCS:-docs/results-variants/$task}
mkdir -p "$docs"
cp "$tmp/variants.txt" "$docs/variants.txt"
# A variant the machine's end cut short (no summary.json: taken back, or the budget ran out) keeps what it
# finished: its evaluations, its training log (gzipped, as afro report reads it), its encoder, its configs and
# its log without JAX's short compiles and Warp's module lines (those of protocol-wait).
file_unfinished() {
  local src=$1 dest=$2 n=$3
  rm -rf "$dest" && mkdir -p "$dest"
  (cd "$src" && find . \( -name eval.jsonl -o -name metrics.jsonl -o -name encoder.safetensors -o -name run.toml \
    -o -name config.toml -o -path './demos/*.json' \) -print0 | tar --null -cf - -T -) | (cd "$dest" && tar -xf -)
  find "$dest" -name metrics.jsonl -exec gzip -9nf {} +
  if [ -f "$tmp/$n.log" ]; then
    mkdir -p "$dest/logs"
    grep -v '^Module \|solver iterations\|To disable\|Finished tracing\|Compiling \|in 0\.[0-9]* sec' "$tmp/$n.log" \
      | gzip -9n > "$dest/logs/$n.log.gz"
  fi
  echo "$machine" > "$dest/machine.txt"
  echo "$n: unfinished, $(find "$dest" -name eval.jsonl -exec cat {} + | grep -c '"epoch"') evaluations filed"
  # `afro report --unfinished` reads a run without summary.json from its path and marks it unfinished; a variant
  # cut before its first evaluation has nothing to report.
  if compgen -G "$dest/*/*/seed*/policy/eval.jsonl" > /dev/null; then
    "${AFRO:-target/release/afro}" report "$dest" --out "$dest" --unfinished 2>&1 | tail -3 | sed "s/^/$n: /"
  fi
}
for n in $names; do
  [ -d "$tmp/$n" ] || { echo "$n: nothing came back"; continue; }
  if ! compgen -G "$tmp/$n/*/*/seed*/summary.json" > /dev/null; then
    file_unfinished "$tmp/$n" "$docs/$n" "$n"
    continue
  fi
  # gpu-results.sh takes one protocol's archive: the variant's out directory with its log at the root.
  cp "$tmp/$n.log" "$tmp/$n/$n.log" 2>/dev/null || true
  tar -C "$tmp/$n" -czf "$tmp/$n.tgz" .
  DOCS="$docs/$n" scripts/gpu-results.sh "$tmp/$n.tgz" "$machine" | sed "s/^/$n: /"
done
# variants-start's PAIR comparison (compare-samplers.sh's table and records), when it ran.
for f in average.md average.jsonl samplers.md samplers.jsonl starts.md starts.jsonl pair.log; do
  if [ -f "$tmp/$f" ]; then cp "$tmp/$f" "$docs/$f"; fi
done
# The scores are each variant's report's (report.csv, written by `afro report`): one row per run; a variant
# without summary.json is marked unfinished, and a top-k over fewer than k evaluations gets the report's `*`.
python3 - "$docs" $names <<'PY'
import csv, pathlib, sys
docs, names = pathlib.Path(sys.argv[1]), sys.argv[2:]
settings = {l.split()[0]: " ".join(l.split()[1:]) for l in (docs / "variants.txt").read_text().splitlines()
            if l.strip() and not l.startswith("#")}
rows = ["| variant | settings | method | evaluations | best | top-3 | top-5 |", "|---|---|---|---|---|---|---|"]
for n in names:
    report = docs / n / "report.csv"
    if not report.is_file():
        continue
    for r in csv.DictReader(report.open()):
        if not r["best"]:
            continue  # a run with no evaluation
        finished = (docs / n / r["task"] / r["method"] / f"seed{r['seed']}" / "summary.json").is_file()
        count = int(r["evaluations"])
        top = [f"{100 * float(r[key]):.1f}{'*' if count < k else ''}" for key, k in (("top3", 3), ("top5", 5))]
        rows.append(f"| {n} | `{settings.get(n, '')}` | {r['method']} | {count}{'' if finished else ' (unfinished)'} | "
                    f"{100 * float(r['best']):.0f} | {top[0]} | {top[1]} |")
table = "\n".join(rows) + "\n"
(docs / "variants.md").write_text(table)
print(table)
PY
