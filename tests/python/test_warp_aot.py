"""scripts/warp_aot.py: the block sizes it records and the CUDA binaries it compiles without a GPU.

The device machine loads `<module identifier>.sm90.cubin` from the directory of the block-size variant it
launches (256 threads unless a tiled launch names its own); this checks that the tool writes real CUBINs under
exactly those names, one per recorded variant, with Warp's bundled NVRTC on this GPU-less machine.
"""
from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

_ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(_ROOT / "mjx_envs" / "python"))  # the script imports afro_envs
wp = pytest.importorskip("warp")

_SCRIPT = _ROOT / "scripts" / "warp_aot.py"
_spec = importlib.util.spec_from_file_location("warp_aot", _SCRIPT)
warp_aot = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(warp_aot)


@wp.kernel(module="unique")
def _scale(a: wp.array(dtype=wp.float32), s: wp.float32):
    i = wp.tid()
    a[i] = a[i] * s


@wp.kernel(module="unique")
def _tile_sum(a: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float32)):
    t = wp.tile_load(a, shape=16)
    wp.tile_store(out, wp.tile_sum(t))


def test_records_launch_blocks_and_compiles_their_cubins(tmp_path, monkeypatch):
    wp.init()
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))
    a = wp.array(np.arange(16, dtype=np.float32), device="cpu")
    out = wp.zeros(1, dtype=wp.float32, device="cpu")
    plain_launch = wp.launch
    with warp_aot.recording_launch_blocks() as blocks:
        wp.launch(_scale, dim=16, inputs=[a, 2.0], device="cpu")
        wp.launch_tiled(_tile_sum, dim=[1], inputs=[a, out], block_dim=64, device="cpu")
    assert wp.launch is plain_launch  # the recording is undone
    assert np.allclose(a.numpy(), 2 * np.arange(16)) and out.numpy()[0] == pytest.approx(240.0)
    scale_mod, tile_mod = _scale.module, _tile_sum.module
    assert blocks == {scale_mod.name: {256}, tile_mod.name: {64}}

    paths = warp_aot.compile_for_cuda(blocks, 90, modules=[scale_mod, tile_mod])
    expected = [tmp_path / m.get_module_identifier(bd) / f"{m.get_module_identifier(bd)}.sm90.cubin"
                for m, bd in ((scale_mod, 256), (tile_mod, 64))]
    assert [pathlib.Path(p) for p in paths] == expected
    for p in expected:
        assert p.read_bytes()[:4] == b"\x7fELF"  # a CUBIN is an ELF image
    # the CPU build (block size 1) lives elsewhere: a GPU variant is a different cache entry
    assert scale_mod.get_module_identifier(1) != scale_mod.get_module_identifier(256)
