"""Peer AHRS baselines run on the same data as the filter: VQF (Laidig & Seel 2023, ``vqf``) and the
x-io Fusion AHRS (Madgwick's revised filter, ``imufusion``). Both are 6-D here (gyro + accel, no
magnetometer), fed the gyro minus the still-start bias (with a few deg/s of bias both diverge), and
their arbitrary initial heading is rotated onto the filter's initial heading so that yaw is
comparable. Each returns None when its package is not installed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.constants import GRAVITY


def _align_heading(q: np.ndarray, R0: np.ndarray, k: int) -> np.ndarray:
    """Rotate world-frame quaternions about world z so that the yaw at sample ``k`` is R0's."""
    # The rotation about world up that best takes sample k onto R0 (Euler yaw is undefined for an
    # IMU mounted x up).
    dR = R0 @ Rotation.from_quat(q[k], scalar_first=True).as_matrix().T
    Rz = Rotation.from_euler("z", np.arctan2(dR[1, 0] - dR[0, 1], dR[0, 0] + dR[1, 1]))
    return (Rz * Rotation.from_quat(q, scalar_first=True)).as_quat(scalar_first=True)


def run_vqf(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, bias0: np.ndarray, R0: np.ndarray,
            k_align: int) -> tuple[np.ndarray, np.ndarray] | None:
    """VQF 6-D orientation (its own rest and motion bias estimation on); (q (n,4) w,x,y,z, bias (n,3))."""
    try:
        from vqf import VQF
    except ImportError:
        return None
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    out = VQF(dt).updateBatch(np.ascontiguousarray(gyro - bias0), np.ascontiguousarray(accel))
    return _align_heading(out["quat6D"], R0, k_align), out["bias"] + bias0


def run_vqf_offline(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, bias0: np.ndarray, R0: np.ndarray,
                    k_align: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Offline VQF (``vqf.offlineVQF``: acausal, the whole record, forward and backward), 6-D, default
    parameters, on the raw samples (it estimates its own bias; the still-start bias is not given to
    it, as a user of the library would run it); (q, bias)."""
    try:
        from vqf import offlineVQF
    except ImportError:
        return None
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    out = offlineVQF(np.ascontiguousarray(gyro, dtype=float), np.ascontiguousarray(accel, dtype=float), None, dt)
    return _align_heading(out["quat6D"], R0, k_align), out["bias"]


def run_imufusion(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, bias0: np.ndarray, R0: np.ndarray,
                  k_align: int) -> tuple[np.ndarray, np.ndarray] | None:
    """x-io Fusion AHRS (gain 0.5, ENU, acceleration rejection 10 deg); (q, bias = the still-start bias)."""
    try:
        import imufusion
    except ImportError:
        return None
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    ahrs = imufusion.Ahrs()
    s = imufusion.AhrsSettings()
    s.convention = imufusion.CONVENTION_ENU
    s.gain = 0.5
    s.gyroscope_range = 2000.0
    s.acceleration_rejection = 10.0
    s.rejection_timeout = int(5.0 / dt)
    s.sample_rate = int(round(1.0 / dt))
    ahrs.set_settings(s)
    ahrs.set_sample_period(dt)
    g_deg = np.degrees(gyro - bias0)
    a_g = accel / GRAVITY
    q = np.empty((t_ns.size, 4))
    # The library's API is one call per sample (~3-8 us each from Python): there is no batch entry.
    for i in range(t_ns.size):
        ahrs.update_no_magnetometer(g_deg[i], a_g[i])
        q[i] = ahrs.get_quaternion()
    return _align_heading(q, R0, k_align), np.tile(bias0, (t_ns.size, 1))
