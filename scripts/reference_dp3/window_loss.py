"""Where in the episode a trained reference-DP3 policy (train.py) still errs: its diffusion loss on every training
window, averaged over a few noise draws, grouped by the step at which the window starts. A policy that cannot
tell where the object is should err most on the windows before the reach, where the demos' actions depend on
the object's position and on little else.

    $REF_PY scripts/reference_dp3/window_loss.py X.zarr CKPT [--draws 4]
"""
from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import reference  # noqa: E402  (puts the reference on the path)
import numpy as np  # noqa: E402
import torch  # noqa: E402
from diffusion_policy_3d.dataset.metaworld_dataset import MetaworldDataset  # noqa: E402

BINS = ((-1, 10), (10, 20), (20, 30), (30, 40), (40, 60), (60, 90), (90, 1000))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("zarr")
    ap.add_argument("checkpoint")
    ap.add_argument("--draws", type=int, default=4, help="noise draws per window")
    a = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    ds = MetaworldDataset(a.zarr, horizon=16, pad_before=1, pad_after=7, seed=42, val_ratio=0.0)
    saved = torch.load(a.checkpoint, map_location="cpu")
    policy = reference.build_for(ds, reference.dims(saved.get("down_dims", "64,128,256"))).eval()
    policy.load_state_dict(saved["state_dict"])
    first_step = reference.window_first_steps(ds)
    loss = np.zeros(len(ds))
    with torch.no_grad():
        for _ in range(a.draws):
            for i in range(0, len(ds), 128):
                items = [ds[j] for j in range(i, min(i + 128, len(ds)))]
                obs = {k: torch.stack([x["obs"][k] for x in items]) for k in ("point_cloud", "agent_pos")}
                nobs = policy.normalizer.normalize(obs)
                nact = policy.normalizer["action"].normalize(torch.stack([x["action"] for x in items]))
                cond = policy.obs_encoder({k: v[:, :2].reshape(-1, *v.shape[2:]) for k, v in nobs.items()})
                t = torch.randint(0, policy.noise_scheduler.config.num_train_timesteps, (len(items),)).long()
                noisy = policy.noise_scheduler.add_noise(nact, torch.randn(nact.shape), t)
                pred = policy.model(sample=noisy, timestep=t, global_cond=cond.reshape(len(items), -1))
                loss[i:i + len(items)] += ((pred - nact) ** 2).mean(dim=(1, 2)).numpy() / a.draws
    total = loss.sum()
    print("| window's first step | windows | mean loss | share of the total loss |")
    print("|---|---|---|---|")
    for lo, hi in BINS:
        m = (first_step >= lo) & (first_step < hi)
        if m.any():
            print(f"| {lo}-{min(hi, int(first_step.max()) + 1) - 1} | {m.sum()} | {loss[m].mean():.4f} | "
                  f"{loss[m].sum() / total:.0%} |")
    print(f"| all | {len(ds)} | {loss.mean():.4f} | 100% |")


if __name__ == "__main__":
    main()
