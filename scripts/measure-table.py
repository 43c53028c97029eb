#!/usr/bin/env python3
"""The table of scripts/measure-pretrain.sh's variants: python3 scripts/measure-table.py OUT [NAME ...].
Per variant: spread and the three probe R² (minus the random inits' mean), and the last logged loss terms."""
import gzip
import json
import pathlib
import sys

out = pathlib.Path(sys.argv[1])
names = sys.argv[2:] or sorted(p.parent.name for p in out.glob("*/probes.json"))
rows, random = [], None
for name in names:
    probes = out / name / "probes.json"
    if not probes.is_file():
        continue
    p = json.loads(probes.read_text())
    label, enc = p["encoders"][0]
    # A run directory (scripts/measure-pretrain.sh) or a copy of its two files (docs/pretrain-variants/).
    # Filed copies keep the log gzipped (metrics.jsonl.gz).
    metrics = [m for pattern in (f"{name}/*/pretrain-afro/seed*/metrics.jsonl*", f"{name}/metrics.jsonl*")
               for m in sorted(out.glob(pattern))]
    text = lambda m: (gzip.decompress(m.read_bytes()).decode() if m.suffix == ".gz" else m.read_text())
    last = json.loads(text(metrics[0]).splitlines()[-1]) if metrics else {}
    rows.append((name, enc, last))
    random = random or p["random"]

keys = ["spread", "agent_pos", "action_chunk", "state_change"]
mean = {k: sum(r[k] for r in random) / len(random) for k in keys}
std = {k: (sum((r[k] - mean[k]) ** 2 for r in random) / (len(random) - 1)) ** 0.5 for k in keys}
print("| variant | spread | agent_pos R² | action chunk R² | state change R² | loss_fwd | fwd_pred_std | fwd_target_std | fwd_inv | fwd_var | fwd_cov |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
print(f"| random init ({len(random)} seeds) | " + " | ".join(f"{mean[k]:.3f} ± {std[k]:.3f}" for k in keys) + " | | | | | | |")
for name, enc, last in rows:
    cells = [f"{enc[k]:.3f} ({enc[k] - mean[k]:+.3f})" for k in keys]
    cells += [f"{last[k]:.3f}" if k in last else "-" for k in
              ["loss_fwd", "fwd_pred_std", "fwd_target_std", "fwd_inv", "fwd_var", "fwd_cov"]]
    print(f"| {name} | " + " | ".join(cells) + " |")
