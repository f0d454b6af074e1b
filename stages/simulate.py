"""DVC stage ``simulate``: the bundled sample flight and static calibration log, from params.yaml."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pipeline.sim.simulate import SimConfig, simulate
from pipeline.sim.trajectory import SurveyPlan
from stages.common import load_params, run_stage

_PLAN_FIELDS = {f.name for f in dataclasses.fields(SurveyPlan)}
_CONFIG_FIELDS = {f.name for f in dataclasses.fields(SimConfig)} - {"plan", "kind"}


def config_from_params(kind: str, p: dict) -> SimConfig:
    """A :class:`SimConfig` from one params.yaml entry (unknown keys are an error, not ignored)."""
    from pipeline.errors import ConfigError

    p = dict(p)
    p.pop("file", None)
    plan = p.pop("plan", {}) or {}
    unknown = (set(p) - _CONFIG_FIELDS) | {f"plan.{k}" for k in set(plan) - _PLAN_FIELDS}
    if unknown:
        raise ConfigError(f"simulate.{kind}: unknown parameters {', '.join(sorted(unknown))}")
    if "distortion" in p:
        p["distortion"] = tuple(p["distortion"])
    if "lever_arm_m" in p:
        p["lever_arm_m"] = tuple(p["lever_arm_m"])
    cfg = SimConfig(kind=kind, plan=dataclasses.replace(SurveyPlan(), **plan), **p)
    if kind == "static" and "camera" not in p:
        cfg = dataclasses.replace(cfg, camera=False)
    if kind == "static" and "truth" not in p:
        cfg = dataclasses.replace(cfg, truth=False)
    return cfg


def main() -> None:
    params = load_params("simulate")
    out_dir = Path(params.get("out_dir", "data/sample"))
    for kind in ("static", "flight"):
        entry = params.get(kind)
        if not entry:
            continue
        target = out_dir / entry["file"]
        truth = simulate(config_from_params(kind, entry), target)
        counts = ", ".join(f"{k} {v}" for k, v in truth["message_counts"].items())
        print(f"simulate: wrote {target} ({truth['format']}, {truth['duration_s']:g} s: {counts})")


if __name__ == "__main__":
    run_stage(main)
