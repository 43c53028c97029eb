"""metaworld 3.1.1 on mujoco 3.17: its mocap weld reset writes 11 values into rows that now have 12
(mjNEQDATA grew). The fix writes the same 11 values into the first 11 entries; the environments here use the
same values for their own scenes."""

from __future__ import annotations

import contextlib

import mujoco

# anchor (3) = 0, relative pose position (3) = 0, quaternion (-1, 0, 0, 0), torque scale 5.
WELD_DATA = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)


def set_mocap_welds(m: mujoco.MjModel) -> None:
    for i in range(m.neq):
        if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            m.eq_data[i, : len(WELD_DATA)] = WELD_DATA


def _reset_mocap_welds(self) -> None:
    if self.model.nmocap > 0:
        set_mocap_welds(self.model)


def patch_metaworld() -> None:
    """Replaces metaworld's SawyerMocapBase.reset_mocap_welds with the fixed one (for good)."""
    from metaworld.sawyer_xyz_env import SawyerMocapBase  # pylint: disable=import-outside-toplevel

    if not hasattr(SawyerMocapBase, "reset_mocap_welds"):
        raise RuntimeError("metaworld.sawyer_xyz_env.SawyerMocapBase has no reset_mocap_welds (not metaworld 3.1.1?)")
    SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


@contextlib.contextmanager
def patched_metaworld():
    """The fix for the duration of a `with` block."""
    from metaworld.sawyer_xyz_env import SawyerMocapBase  # pylint: disable=import-outside-toplevel

    original = SawyerMocapBase.reset_mocap_welds
    patch_metaworld()
    try:
        yield
    finally:
        SawyerMocapBase.reset_mocap_welds = original
