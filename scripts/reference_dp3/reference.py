"""The reference DP3 policy (YanjieZe/3D-Diffusion-Policy's `DP3` class, imported from a checkout, unmodified)
built with our config's sizes, for the cross-check in README.md: does the authors' own training code, given our
demos, learn what ours does not?

The checkout is found at $DP3_CODE (the folder holding the `diffusion_policy_3d` package). Its `pytorch3d`
import is only used by code paths these scripts never run, so a stand-in module takes its place.
"""
from __future__ import annotations

import os
import sys
import types

DP3_CODE = os.environ.get("DP3_CODE", "")
if not os.path.isdir(os.path.join(DP3_CODE, "diffusion_policy_3d")):
    raise SystemExit(f"DP3_CODE={DP3_CODE!r} does not hold the reference's diffusion_policy_3d package "
                     "(see scripts/reference_dp3/README.md)")
sys.path.insert(0, DP3_CODE)
_p3d = types.ModuleType("pytorch3d")
_p3d.ops = types.ModuleType("pytorch3d.ops")
sys.modules.setdefault("pytorch3d", _p3d)
sys.modules.setdefault("pytorch3d.ops", _p3d.ops)

import numpy as np  # noqa: E402
from diffusers.schedulers.scheduling_ddim import DDIMScheduler  # noqa: E402
from diffusion_policy_3d.policy.dp3 import DP3  # noqa: E402


class _Leaf:
    """A shape entry the reference's dict_apply treats as a leaf, as it does hydra's DictConfig."""

    def __init__(self, **kw):
        self.kw = kw

    def __getitem__(self, k):
        return self.kw[k]


class _Config(dict):
    """The encoder config: the reference sets `in_channels` as an attribute, then splats it as keywords."""

    def __setattr__(self, k, v):
        self[k] = v


def build(down_dims=(64, 128, 256), points=512, state_dim=9, action_dim=4):
    """DP3 as the reference's dp3.yaml builds it (DDIM with 100 training and 10 inference steps, squared-cosine
    betas, clipped 'sample' prediction; horizon 16, 2 observed, 8 executed; FiLM U-Net; the LayerNorm PointNet
    of 64 features), with `down_dims` ours (configs/laptop.toml: 64, 128, 256)."""
    sched = DDIMScheduler(num_train_timesteps=100, beta_start=1e-4, beta_end=0.02, beta_schedule="squaredcos_cap_v2",
                          clip_sample=True, set_alpha_to_one=True, steps_offset=0, prediction_type="sample")
    shape_meta = {"obs": {"point_cloud": _Leaf(shape=[points, 3], type="point_cloud"),
                          "agent_pos": _Leaf(shape=[state_dim], type="low_dim")},
                  "action": {"shape": [action_dim]}}
    return DP3(shape_meta=shape_meta, noise_scheduler=sched, horizon=16, n_action_steps=8, n_obs_steps=2,
               num_inference_steps=10, obs_as_global_cond=True, diffusion_step_embed_dim=128,
               down_dims=list(down_dims), kernel_size=5, n_groups=8, condition_type="film",
               use_down_condition=True, use_mid_condition=True, use_up_condition=True, encoder_output_dim=64,
               crop_shape=None, use_pc_color=False, pointnet_type="pointnet",
               pointcloud_encoder_cfg=_Config(in_channels=3, out_channels=64, use_layernorm=True,
                                              final_norm="layernorm", normal_channel=False))


def dims(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(","))


def build_for(ds, down_dims=(64, 128, 256)):
    """`build` sized by a MetaworldDataset's own arrays (agent_pos is 12 wide with demos.object_in_state)."""
    rb = ds.replay_buffer
    return build(down_dims, points=rb["point_cloud"].shape[1], state_dim=rb["state"].shape[1],
                 action_dim=rb["action"].shape[1])


def window_first_steps(ds) -> np.ndarray:
    """The step of its episode at which each of a MetaworldDataset's windows starts (-1: padded before it). The
    sampler's rows are buffer start, buffer end, sample start, sample end; padding shows as sample start > 0."""
    rows = ds.sampler.indices
    ends = ds.replay_buffer.episode_ends[:]
    episode_start = np.concatenate([[0], ends[:-1]])[np.searchsorted(ends, rows[:, 0], side="right")]
    return rows[:, 0] - episode_start - rows[:, 2]
