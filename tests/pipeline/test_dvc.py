"""`dvc repro` on a copy of the repository: runs offline end to end, a second run does nothing,
a fuse parameter reruns fuse and report only, and a new flight is the only one processed."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
SMALL = {
    "static": {"file": "static.mcap", "duration_s": 240, "seed": 2, "imu_preset": "consumer"},
    "flight": {"file": "flight.mcap", "duration_s": 60, "seed": 1, "imu_preset": "consumer", "fps": 5,
               "texture_px": 1024, "image_format": "jpeg",
               "plan": {"static_start_s": 8.0, "static_end_s": 4.0, "altitude_m": 12.0, "climb_rate_m_s": 3.0,
                        "leg_length_m": 30.0, "leg_spacing_m": 10.0, "turn_sigma_s": 0.8}},
}


def dvc(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, DVC_NO_ANALYTICS="1", PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    exe = shutil.which("dvc", path=env["PATH"])
    res = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    return res


def ran(res: subprocess.CompletedProcess) -> set[str]:
    return {line.split("'")[1] for line in res.stdout.splitlines() if line.startswith("Running stage '")}


@pytest.fixture(scope="module")
def repo(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dvcrepo")
    # The library is linked, not copied: numba keys its on-disk cache by the source file's path, so a
    # copy would compile every kernel again in each stage's process (two minutes of the test's three).
    (root / "pipeline").symlink_to(REPO / "pipeline", target_is_directory=True)
    shutil.copytree(REPO / "stages", root / "stages", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("dvc.yaml", ".dvcignore", ".gitignore"):
        shutil.copy(REPO / name, root / name)
    (root / ".dvc").mkdir()
    shutil.copy(REPO / ".dvc" / "config", root / ".dvc" / "config")
    shutil.copy(REPO / ".dvc" / ".gitignore", root / ".dvc" / ".gitignore")
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["simulate"].update(SMALL)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (root / "data" / "logs").mkdir(parents=True)
    shutil.copy(REPO / "data" / "logs" / "README.md", root / "data" / "logs" / "README.md")
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    return root


def test_repro_runs_every_stage_then_nothing(repo):
    first = dvc(repo, "repro")
    assert ran(first) == {"simulate", "ingest", "allan", "flow", "fuse", "report"}
    assert (repo / "data/report/flight/report.html").exists() and (repo / "data/report/index.html").exists()
    assert (repo / "data/metrics.json").exists() and (repo / "data/plots/rmse.csv").exists()
    second = dvc(repo, "repro")
    assert ran(second) == set() and "up to date" in second.stdout
    shown = dvc(repo, "metrics", "show")
    assert "rmse_total_fused" in shown.stdout


def test_a_fuse_parameter_reruns_fuse_and_report_only(repo):
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["fuse"]["noise"] = None
    params["fuse"]["noise_datasheet"] = "bmi088"
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    res = dvc(repo, "repro")
    assert ran(res) == {"fuse", "report"}
    assert '"noise_source": "datasheet"' in (repo / "data/metrics.json").read_text()


PX4_LOG = REPO.parent / "shared" / "data" / "px4" / "sample_px4_events.ulg"


def test_a_log_dropped_into_data_logs_is_the_only_one_processed(repo):
    """Adding flights is one step: a log into data/logs/ (any format, found by content), then
    `dvc repro`; params.yaml is not touched, and the other flights are skipped."""
    shutil.copy(repo / "data/sample/flight.mcap", repo / "data/logs/second.mcap")
    new = {"second"}
    if PX4_LOG.exists():
        shutil.copy(PX4_LOG, repo / "data/logs/px4flight.ulg")
        new.add("px4flight")
    res = dvc(repo, "repro")
    assert {"ingest", "flow", "fuse", "report"} <= ran(res)
    out = res.stdout
    assert "ingest: 2 flight(s) unchanged, skipped" in out  # the calibration log and the first flight
    assert "flow: 1 flight(s) unchanged, skipped" in out and "fuse: 1 flight(s) unchanged, skipped" in out
    assert "allan: data/flights/static unchanged, skipped" in out
    for name in new:
        assert (repo / f"data/report/{name}/report.html").exists()
    assert (repo / "data/logs/second.mcap").exists()  # the user's logs are never touched
    if "px4flight" in new:
        import pyarrow.parquet as pq

        att = pq.read_table(repo / "data/fuse/px4flight/attitude.parquet", columns=["estimator"])
        assert "px4_ekf2" in set(att.column("estimator").to_pylist())


def test_every_stage_depends_on_the_code_its_results_are_keyed_by():
    """dvc.yaml's deps of each stage cover the code its per-flight key hashes (stages/*_CODE): a change
    there (the flow stage's AHRS prior lives in pipeline/estimation) must rerun the stage under
    `dvc repro` too, not only under the stage's own key."""
    from stages.allan import ALLAN_CODE
    from stages.flow import FLOW_CODE
    from stages.fuse import FUSE_CODE
    from stages.ingest import INGEST_CODE
    from stages.report import REPORT_CODE

    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    for name, code in (("ingest", INGEST_CODE), ("allan", ALLAN_CODE), ("flow", FLOW_CODE), ("fuse", FUSE_CODE),
                       ("report", REPORT_CODE)):
        deps = set(stages[name]["deps"])
        missing = [c for c in code if not any(c == d or c.startswith(d.rstrip("/") + "/") for d in deps)]
        assert not missing, f"stage {name}: dvc.yaml deps lack {missing}"
