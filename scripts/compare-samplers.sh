#!/usr/bin/env bash
# Two acting choices on the same policies, a paired comparison with no training noise in it. PAIR=ddim (the
# default): the two DDIM updates (`policy.model.sampler.ddim_update`, `afro eval --ddim-update
# textbook|diffusers_0_11`) on the same episodes, into OUT/samplers.md (a table) and OUT/samplers.jsonl. PAIR=ema:
# a `policy.ema` run's averaged parameters against its optimised ones (`afro eval --online`; `last.safetensors`
# only) on the same episodes, into OUT/average.md and OUT/average.jsonl. PAIR=starts: the demos' own initial
# states against EPISODES fresh ones of SEED, into OUT/starts.md and OUT/starts.jsonl: does the policy reproduce
# its own demos, or fail there too? The demos' starts are those of the checkpoint's run's demo set
# (RUN/demos/TASK.mcap for RUN/TASK/METHOD/seedN/policy/CK: `afro eval --starts-of`, every kept episode whatever
# the filter dropped), or with DEMO_SEED set (or no such file) episodes 0..EPISODES-1 of that seed, which are
# the training episodes only when the demos kept every candidate.
#   [PAIR=ddim|ema|starts EPISODES=50 SEED=1000 DEMO_SEED=0] [AFRO="python3 -m afro"] scripts/compare-samplers.sh OUT CHECKPOINT...
# (AFRO: the command that runs afro, target/release/afro here; on the device the wheel's `python3 -m afro`.)
set -euo pipefail
out=$1; shift
read -ra afro <<< "${AFRO:-target/release/afro}"
episodes=${EPISODES:-50} seed=${SEED:-1000} pair=${PAIR:-ddim}
seeds=("$seed" "$seed")
case $pair in
  ddim) name=samplers first=textbook second=diffusers_0_11
        choices=("--ddim-update textbook" "--ddim-update diffusers_0_11") ;;
  ema) name=average first=averaged second=online choices=("" "--online") ;;
  starts) name=starts first=demos_starts second=fresh_starts choices=("" "") seeds=("${DEMO_SEED:-0}" "$seed") ;;
  *) echo "PAIR=$pair: expected ddim, ema or starts" >&2; exit 2 ;;
esac
labels=("$first" "$second")
mkdir -p "$out"
: > "$out/$name.jsonl"
for ck in "$@"; do
  for i in 0 1; do
    # `afro eval --json` writes the result as one object; the .jsonl takes it as one line, tagged with the choice.
    rm -f "$out/eval.json"
    # shellcheck disable=SC2086
    # RUN/TASK/METHOD/seedN/policy/CK -> RUN/demos/TASK.mcap
    task_dir=${ck%/*/*/*/*}
    demos=${task_dir%/*}/demos/${task_dir##*/}.mcap
    if [ "$pair" = starts ] && [ "$i" = 0 ] && [ -z "${DEMO_SEED:-}" ] && [ -f "$demos" ]; then
      episodes_of=(--starts-of "$demos")
    else
      episodes_of=(--episodes "$episodes" --seed "${seeds[$i]}")
    fi
    "${afro[@]}" eval "$ck" "${episodes_of[@]}" ${choices[$i]} --json "$out/eval.json" 2>&1 \
      | grep ' success ' | tail -1
    python3 -c 'import json, sys; r = json.load(open(sys.argv[1])); r["choice"] = sys.argv[2]; print(json.dumps(r))' \
      "$out/eval.json" "${labels[$i]}" >> "$out/$name.jsonl"
  done
done
rm -f "$out/eval.json"
python3 - "$out/$name" "$first" "$second" <<'PY'
import json, sys, pathlib
stem, first, second = pathlib.Path(sys.argv[1]), *sys.argv[2:]
rows = [json.loads(l) for l in stem.with_suffix(".jsonl").read_text().splitlines() if l.strip()]
by = {}
for r in rows:
    by.setdefault(r["checkpoint"], {})[r["choice"]] = r
lines = [f"| checkpoint | episodes | {first} | {second} | difference |", "|---|---|---|---|---|"]
for ck, u in by.items():
    name = "/".join(pathlib.Path(ck).parts[-6:])  # RUN/TASK/METHOD/seedN/policy/FILE: a variant names its RUN
    a, b = u.get(first), u.get(second)
    if a and b:
        # PAIR=starts runs a demo set's starts on one side, so the two sides' episode counts can differ.
        n = str(a["episodes"]) if a["episodes"] == b["episodes"] else f"{a['episodes']} / {b['episodes']}"
        lines.append(f"| `{name}` | {n} | {100 * a['success_rate']:.0f} | {100 * b['success_rate']:.0f} | "
                     f"{100 * (b['success_rate'] - a['success_rate']):+.0f} |")
stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
