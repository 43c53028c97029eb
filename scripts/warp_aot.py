"""Compiles the Warp CUDA kernels of Adroit tasks ahead of time, here, for a GPU machine to start warm.

A fresh device machine spent ~200 s of its first PPO evaluation compiling MJX-Warp's kernels (the pen, started
after the door on a warm cache, reached its first evaluation in 46 s). Warp's NVRTC compiles CUDA without a GPU,
so this runs each task's environments on the CPU (which creates and launches every kernel module), records the
block size each module is launched with on a GPU (256 unless a tiled launch names one), and compiles those
variants for `--arch` into the kernel cache (WARP_CACHE_PATH). A module the GPU run names differently (another
block size, a kernel only CUDA takes) is simply compiled there as before.

    WARP_CACHE_PATH=DIR python scripts/warp_aot.py adroit-door --batches 128,4096 [--arch 90]
    WARP_CACHE_PATH=DIR python scripts/warp_aot.py dial-turn --batches 25,50 --points 512

With `--points` the environments also render point clouds (the demos' and the evaluation's renderer kernels),
through the expert rollout the demos use.

`--arch 90` is sm_90 (H100 and H200). CUBIN, not PTX: the device's driver (CUDA 13.0) is older than Warp's
toolkit (13.4), and Warp then loads CUBIN.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from typing import Iterator

import jax
import jax.numpy as jnp
import warp as wp
from warp._src import context as wpc

from afro_envs import suite
from afro_loops.rollout import ExpertCollector

CUDA_DEFAULT_BLOCK = 256  # Warp's CUDA launch block size when a launch names none


@contextlib.contextmanager
def recording_launch_blocks() -> Iterator[dict[str, set[int]]]:
    """While open, wp.launch / wp.launch_tiled note per module the block size a CUDA launch would use."""
    blocks: dict[str, set[int]] = {}
    originals = wp.launch, wp.launch_tiled

    def wrap(launch):
        def recorded(kernel, *args, **kwargs):
            bd = kwargs.get("block_dim")
            blocks.setdefault(kernel.module.name, set()).add(bd if bd and bd > 0 else CUDA_DEFAULT_BLOCK)
            return launch(kernel, *args, **kwargs)

        return recorded

    wp.launch, wp.launch_tiled = (wrap(f) for f in originals)
    try:
        yield blocks
    finally:
        wp.launch, wp.launch_tiled = originals


def compile_for_cuda(blocks: dict[str, set[int]], arch: int, modules=None) -> list[str]:
    """Compiles each loaded kernel module (or those of `modules`) for sm_`arch` at every block size `blocks`
    names for it (256 if none), into Warp's kernel cache. Returns the CUBIN paths, which a CUDA device of that
    arch loads instead of compiling."""
    paths = []
    for module in modules if modules is not None else list(wpc.user_modules.values()):
        if not module.execs or not module.kernels:
            continue  # never loaded here, or holds no kernel of its own (e.g. the FFI helpers)
        for bd in sorted(blocks.get(module.name, {CUDA_DEFAULT_BLOCK})):
            options = module.resolve_options(wp.config, block_dim=bd)
            ident = module.get_module_identifier(bd)  # the cache directory of this block-size variant
            module._compile(None, None, None, output_arch=arch, use_ptx=False, options=options)  # pylint: disable=protected-access
            name = module._get_compile_output_name(None, arch, "", False, block_dim=bd)  # pylint: disable=protected-access
            paths.append(os.path.join(wp.config.kernel_cache_dir, ident, name))
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("tasks", nargs="+", help="tasks whose kernels to compile (one cache for all)")
    ap.add_argument("--batches", default="128,4096", help="the batch sizes the GPU run builds (eval, training)")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--points", type=int, default=0, help="render point clouds of this size too (0: physics only)")
    ap.add_argument("--no-retaining-wall", action="store_true", help="the MetaWorld scenes without their table wall")
    ap.add_argument("--render-sites", action="store_true", help="the MetaWorld scenes with their sites drawn")
    a = ap.parse_args()
    scene = {"retaining_wall": not a.no_retaining_wall, "render_sites": a.render_sites}
    start = time.time()
    with recording_launch_blocks() as blocks:
        for task in a.tasks:
            for b in (int(x) for x in a.batches.split(",")):
                if a.points > 0:
                    ExpertCollector(task, batch=b, points=a.points, steps=2, **scene).collect(0, 0)
                    continue
                env = suite.build(task, b, points=0, impl="warp", **scene).env
                state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), b))
                state = jax.jit(jax.vmap(env.step))(state, jnp.zeros((b, env.action_size)))
                jax.block_until_ready(state.obs)
            print(f"{task}: environments ran on the CPU ({time.time() - start:.0f} s so far)", flush=True)
    start = time.time()
    paths = compile_for_cuda(blocks, a.arch)
    print(f"{' '.join(a.tasks)}: {len(paths)} module variants compiled for sm_{a.arch} in {time.time() - start:.0f} s "
          f"into {wp.config.kernel_cache_dir}")


if __name__ == "__main__":
    main()
