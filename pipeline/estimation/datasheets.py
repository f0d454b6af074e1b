"""Datasheet noise values of common IMUs, as the manufacturers print them (no imports beyond the
standard library, so that the CLI can list them cheaply)."""

from __future__ import annotations

import math
from dataclasses import dataclass

_DEG = math.pi / 180.0
_G = 9.80665


@dataclass(frozen=True)
class Datasheet:
    """Values as a datasheet prints them, in its units; ``None`` where it gives none."""

    name: str
    reference: str
    gyro_noise_density_dps_rthz: float | None = None  # deg/s/sqrt(Hz)
    gyro_arw_deg_rt_h: float | None = None  # deg/sqrt(h) (tactical parts quote ARW instead)
    gyro_bias_instability_deg_h: float | None = None  # deg/h, in-run
    accel_noise_density_ug_rthz: float | None = None  # ug/sqrt(Hz)
    accel_vrw_m_s_rt_h: float | None = None  # m/s/sqrt(h)
    accel_bias_instability_ug: float | None = None
    notes: str = ""

    def gyro_white(self) -> float:
        if self.gyro_noise_density_dps_rthz is not None:
            return self.gyro_noise_density_dps_rthz * _DEG
        return self.gyro_arw_deg_rt_h * _DEG / 60.0  # deg/sqrt(h) -> rad/s/sqrt(Hz): / sqrt(3600 s/h)

    def accel_white(self) -> float | None:
        if self.accel_noise_density_ug_rthz is not None:
            return self.accel_noise_density_ug_rthz * 1e-6 * _G
        if self.accel_vrw_m_s_rt_h is not None:
            return self.accel_vrw_m_s_rt_h / 60.0
        return None


#: Typical values from the manufacturers' datasheets (revision named; check yours). MEMS datasheets
#: rarely state bias instability or rate random walk: those come from CONSERVATIVE_DEFAULT, flagged.
DATASHEETS: dict[str, Datasheet] = {d.name: d for d in (
    Datasheet("bmi088", "Bosch Sensortec BMI088 data sheet BST-BMI088-DS001 rev 1.4 (2018), table 1-2: "
              "gyro output noise density 0.014 deg/s/sqrt(Hz), accel noise density 175 ug/sqrt(Hz)",
              gyro_noise_density_dps_rthz=0.014, accel_noise_density_ug_rthz=175.0),
    Datasheet("icm20602", "TDK InvenSense ICM-20602 datasheet DS-000176 rev 1.0 (2016): gyro rate noise spectral "
              "density 0.004 deg/s/sqrt(Hz), accel noise spectral density 100 ug/sqrt(Hz)",
              gyro_noise_density_dps_rthz=0.004, accel_noise_density_ug_rthz=100.0),
    Datasheet("icm42688p", "TDK InvenSense ICM-42688-P datasheet DS-000347 rev 1.2: gyro rate noise spectral "
              "density 0.0028 deg/s/sqrt(Hz), accel noise spectral density 70 ug/sqrt(Hz)",
              gyro_noise_density_dps_rthz=0.0028, accel_noise_density_ug_rthz=70.0),
    Datasheet("mpu6000", "InvenSense MPU-6000/MPU-6050 product specification PS-MPU-6000A-00 rev 3.4: gyro total "
              "rms noise spectral density 0.005 deg/s/sqrt(Hz), accel power spectral density 400 ug/sqrt(Hz)",
              gyro_noise_density_dps_rthz=0.005, accel_noise_density_ug_rthz=400.0),
    Datasheet("adis16448", "Analog Devices ADIS16448 data sheet rev. G, table 1: gyro in-run bias stability "
              "14.5 deg/h, angular random walk 0.66 deg/sqrt(h); accel in-run bias stability 0.25 mg, velocity "
              "random walk 0.11 m/s/sqrt(h) (the IMU of the EuRoC MAV dataset)",
              gyro_arw_deg_rt_h=0.66, gyro_bias_instability_deg_h=14.5, accel_vrw_m_s_rt_h=0.11,
              accel_bias_instability_ug=250.0),
    Datasheet("adis16470", "Analog Devices ADIS16470 data sheet rev. C, table 1: gyro in-run bias stability 8 deg/h, "
              "angular random walk 0.34 deg/sqrt(h); accel in-run bias stability 13 ug, velocity random walk "
              "0.037 m/s/sqrt(h)",
              gyro_arw_deg_rt_h=0.34, gyro_bias_instability_deg_h=8.0, accel_vrw_m_s_rt_h=0.037,
              accel_bias_instability_ug=13.0),
)}

