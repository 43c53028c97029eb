"""Trains the reference DP3 (reference.py) on a DP3 zarr dataset (`afro export dp3 DEMOS.mcap --out X.zarr`) with
the reference's own dataset, normaliser and loss, and our laptop schedule: AdamW (0.95, 0.999), weight decay 1e-6,
cosine decay after a linear warm-up, no moving average. Saves the policy every --save-every epochs.

    $REF_PY scripts/reference_dp3/train.py X.zarr OUT [--epochs 60 --batch 32 --lr 1e-3 --warmup 20 --seed 0]
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import reference  # noqa: E402  (puts the reference on the path)
import numpy as np  # noqa: E402
import torch  # noqa: E402
from diffusers.optimization import get_cosine_schedule_with_warmup  # noqa: E402
from diffusion_policy_3d.dataset.metaworld_dataset import MetaworldDataset  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("zarr")
    ap.add_argument("out", type=pathlib.Path)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--save-every", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--down-dims", default="64,128,256")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--oversample-first", default=None, metavar="STEPS:FACTOR",
                    help="draw the windows that start in an episode's first STEPS steps FACTOR times as often "
                         "(with replacement; beyond the reference, a probe of where its signal is)")
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    # Every episode trains, as ours do (the reference holds out 2 %).
    ds = MetaworldDataset(a.zarr, horizon=16, pad_before=1, pad_after=7, seed=42, val_ratio=0.0)
    policy = reference.build_for(ds, reference.dims(a.down_dims))
    policy.set_normalizer(ds.get_normalizer())
    sampler = None
    if a.oversample_first:
        steps, factor = (float(x) for x in a.oversample_first.split(":"))
        weights = np.where(reference.window_first_steps(ds) < steps, factor, 1.0)
        sampler = torch.utils.data.WeightedRandomSampler(torch.as_tensor(weights), len(ds), replacement=True)
        print(f"oversampling {int((weights > 1).sum())} windows {factor:g}x", flush=True)
    loader = torch.utils.data.DataLoader(ds, batch_size=a.batch, shuffle=sampler is None, sampler=sampler,
                                         num_workers=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=a.lr, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    sched = get_cosine_schedule_with_warmup(opt, a.warmup, len(loader) * a.epochs)
    print(f"{len(ds)} windows, {len(loader)} batches an epoch", flush=True)
    t0 = time.time()
    for epoch in range(1, a.epochs + 1):
        losses = []
        for batch in loader:
            loss, _ = policy.compute_loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        print(f"epoch {epoch} loss {np.mean(losses):.4f} {time.time() - t0:.0f} s", flush=True)
        if epoch % a.save_every == 0:
            torch.save({"state_dict": policy.state_dict(), "epoch": epoch, "down_dims": a.down_dims},
                       a.out / f"epoch{epoch}.pt")


if __name__ == "__main__":
    main()
