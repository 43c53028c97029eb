#!/usr/bin/env bash
# The two DDIM updates (`policy.model.sampler.ddim_update`) on the same policies and the same episodes: each
# checkpoint evaluated with `textbook` and with `diffusers_0_11` (`afro eval --ddim-update`), a paired
# comparison with no training noise in it. Writes OUT/samplers.md (a table) and OUT/samplers.jsonl.
#   [EPISODES=50 SEED=1000] [AFRO="python3 -m afro"] scripts/compare-samplers.sh OUT CHECKPOINT...
# (AFRO: the command that runs afro, target/release/afro here; on the device the wheel's `python3 -m afro`.)
set -euo pipefail
out=$1; shift
read -ra afro <<< "${AFRO:-target/release/afro}"
episodes=${EPISODES:-50} seed=${SEED:-1000}
mkdir -p "$out"
: > "$out/samplers.jsonl"
for ck in "$@"; do
  for update in textbook diffusers_0_11; do
    # `afro eval --json` writes the result as one object; samplers.jsonl takes it as one line.
    rm -f "$out/eval.json"
    "${afro[@]}" eval "$ck" --episodes "$episodes" --seed "$seed" --ddim-update "$update" --json "$out/eval.json" 2>&1 \
      | grep ' success ' | tail -1
    python3 -c 'import json, sys; print(json.dumps(json.load(open(sys.argv[1]))))' "$out/eval.json" >> "$out/samplers.jsonl"
  done
done
rm -f "$out/eval.json"
python3 - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
rows = [json.loads(l) for l in (out / "samplers.jsonl").read_text().splitlines() if l.strip()]
by = {}
for r in rows:
    by.setdefault(r["checkpoint"], {})[r["ddim_update"]] = r
lines = ["| checkpoint | episodes | textbook | diffusers_0_11 | difference |", "|---|---|---|---|---|"]
for ck, u in by.items():
    name = "/".join(pathlib.Path(ck).parts[-5:])  # TASK/METHOD/seedN/policy/FILE, wherever the runs are
    t, d = u.get("textbook"), u.get("diffusers_0_11")
    if t and d:
        lines.append(f"| `{name}` | {t['episodes']} | {100 * t['success_rate']:.0f} | {100 * d['success_rate']:.0f} | "
                     f"{100 * (d['success_rate'] - t['success_rate']):+.0f} |")
(out / "samplers.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
