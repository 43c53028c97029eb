#!/usr/bin/env bash
# Two acting choices on the same policies and the same episodes, a paired comparison with no training noise in
# it. PAIR=ddim (the default): the two DDIM updates (`policy.model.sampler.ddim_update`, `afro eval
# --ddim-update textbook|diffusers_0_11`), into OUT/samplers.md (a table) and OUT/samplers.jsonl. PAIR=ema: a
# `policy.ema` run's averaged parameters against its optimised ones (`afro eval --online`; `last.safetensors`
# only), into OUT/average.md and OUT/average.jsonl.
#   [PAIR=ddim|ema EPISODES=50 SEED=1000] [AFRO="python3 -m afro"] scripts/compare-samplers.sh OUT CHECKPOINT...
# (AFRO: the command that runs afro, target/release/afro here; on the device the wheel's `python3 -m afro`.)
set -euo pipefail
out=$1; shift
read -ra afro <<< "${AFRO:-target/release/afro}"
episodes=${EPISODES:-50} seed=${SEED:-1000} pair=${PAIR:-ddim}
case $pair in
  ddim) name=samplers key=ddim_update first=textbook second=diffusers_0_11
        choices=("--ddim-update textbook" "--ddim-update diffusers_0_11") ;;
  ema) name=average key=parameters first=averaged second=online choices=("" "--online") ;;
  *) echo "PAIR=$pair: expected ddim or ema" >&2; exit 2 ;;
esac
mkdir -p "$out"
: > "$out/$name.jsonl"
for ck in "$@"; do
  for choice in "${choices[@]}"; do
    # `afro eval --json` writes the result as one object; the .jsonl takes it as one line.
    rm -f "$out/eval.json"
    # shellcheck disable=SC2086
    "${afro[@]}" eval "$ck" --episodes "$episodes" --seed "$seed" $choice --json "$out/eval.json" 2>&1 \
      | grep ' success ' | tail -1
    python3 -c 'import json, sys; print(json.dumps(json.load(open(sys.argv[1]))))' "$out/eval.json" >> "$out/$name.jsonl"
  done
done
rm -f "$out/eval.json"
python3 - "$out/$name" "$key" "$first" "$second" <<'PY'
import json, sys, pathlib
stem, key, first, second = pathlib.Path(sys.argv[1]), *sys.argv[2:]
rows = [json.loads(l) for l in stem.with_suffix(".jsonl").read_text().splitlines() if l.strip()]
by = {}
for r in rows:
    by.setdefault(r["checkpoint"], {})[r[key]] = r
lines = [f"| checkpoint | episodes | {first} | {second} | difference |", "|---|---|---|---|---|"]
for ck, u in by.items():
    name = "/".join(pathlib.Path(ck).parts[-6:])  # RUN/TASK/METHOD/seedN/policy/FILE: a variant names its RUN
    a, b = u.get(first), u.get(second)
    if a and b:
        lines.append(f"| `{name}` | {a['episodes']} | {100 * a['success_rate']:.0f} | {100 * b['success_rate']:.0f} | "
                     f"{100 * (b['success_rate'] - a['success_rate']):+.0f} |")
stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
