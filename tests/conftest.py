"""Shared fixtures: small simulated logs, made once per test session."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pipeline.sim.simulate import SimConfig
from pipeline.sim.trajectory import SurveyPlan

#: A short flight that still has every phase (static start, climb, spin, survey, descent, static end).
SHORT_PLAN = SurveyPlan(static_start_s=8.0, static_end_s=4.0, altitude_m=12.0, climb_rate_m_s=3.0,
                        leg_length_m=30.0, leg_spacing_m=10.0, turn_sigma_s=0.8)


def short_flight(duration_s: float = 70.0, **kw) -> SimConfig:
    base = SimConfig(kind="flight", duration_s=duration_s, seed=7, plan=SHORT_PLAN, texture_px=1024, fps=10.0)
    return dataclasses.replace(base, **kw)


@pytest.fixture(scope="session")
def sim_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sim")
