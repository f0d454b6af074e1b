"""The ``flightfuse`` command line: parses arguments, calls the library, prints. No maths here."""

from __future__ import annotations

import os
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from pipeline.errors import FlightfuseError
from pipeline.estimation.datasheets import DATASHEETS

app = typer.Typer(
    name="flightfuse",
    help="Offline reprocessing of UAV flight logs: simulate, inspect, calibrate (Allan), optical flow, fuse.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
console = Console(stderr=True)
# Piped output gets a wide, stable layout instead of rich's 80-column default.
out = Console(width=None if sys.stdout.isatty() else 132)


# The noise-model options fuse, run and batch share (the first given source wins, see `fuse --help`).
DatasheetOption = Annotated[Optional[str], typer.Option(help="A datasheet preset: " + ", ".join(sorted(DATASHEETS)) + ".")]
GyroWhiteOption = Annotated[Optional[float], typer.Option(help="Gyro white noise N \\[rad/s/sqrt(Hz)].")]
GyroRandomWalkOption = Annotated[Optional[float], typer.Option(help="Gyro rate random walk K \\[rad/s^2/sqrt(Hz)].")]
GyroBiasInstabilityOption = Annotated[Optional[float], typer.Option(help="Gyro bias instability B \\[rad/s].")]


class Kind(str, Enum):
    static = "static"
    flight = "flight"


class LogFormat(str, Enum):
    mcap = "mcap"
    ros1 = "ros1"
    ros2_sqlite3 = "ros2-sqlite3"
    ros2_mcap = "ros2-mcap"


def _parse_overrides(items: list[str]) -> dict[str, object]:
    import yaml

    result: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise FlightfuseError(f"--set expects KEY=VALUE (e.g. gyro.white=1e-4), got {item!r}")
        result[key.strip()] = yaml.safe_load(value)
    return result


@app.command(epilog="""[b]Examples[/b]

  flightfuse simulate flight data/flight.mcap --duration 180 --seed 1

  flightfuse simulate static data/static.bag --duration 7200 --no-camera --imu-preset tactical

  flightfuse simulate flight data/flight_ros2 --format ros2-mcap --image raw --set gyro.white=3e-4

  flightfuse simulate flight data/gimbal.mcap --dynamics independent --ground grass --altitude 25
""")
def simulate(
    kind: Annotated[Kind, typer.Argument(help="static: motionless level IMU (calibration log); flight: a multirotor survey.")],
    output: Annotated[Path, typer.Argument(help="Log to write: *.mcap, *.bag, or a ROS 2 bag directory.")],
    duration: Annotated[float, typer.Option(help="Length of the log \\[s].")] = 180.0,
    seed: Annotated[int, typer.Option(help="Random seed: same seed, same log.")] = 0,
    format: Annotated[Optional[LogFormat], typer.Option("--format", help="Container (default: from the file name).")] = None,
    compression: Annotated[str, typer.Option(help="MCAP: zstd|lz4|none; ROS 1: none|bz2|lz4.")] = "none",
    imu_preset: Annotated[str, typer.Option(help="IMU error preset: consumer or tactical.")] = "consumer",
    imu_rate: Annotated[float, typer.Option(help="IMU sample rate \\[Hz].")] = 200.0,
    set_: Annotated[list[str], typer.Option("--set", help="Override an error term, e.g. gyro.white=1e-4 or accel.rate_ramp=[0,0,1e-6].")] = [],
    camera: Annotated[Optional[bool], typer.Option("--camera/--no-camera", help="Record the downward camera (default: flight yes, static no).")] = None,
    fps: Annotated[float, typer.Option(help="Camera frame rate \\[Hz].")] = 20.0,
    image: Annotated[str, typer.Option(help="jpeg (CompressedImage) or raw (mono8 Image).")] = "jpeg",
    width: Annotated[int, typer.Option(help="Image width \\[px].")] = 640,
    height: Annotated[int, typer.Option(help="Image height \\[px].")] = 480,
    focal: Annotated[float, typer.Option(help="Focal length \\[px].")] = 420.0,
    distortion: Annotated[bool, typer.Option("--distortion/--no-distortion", help="Mild plumb_bob lens distortion.")] = True,
    time_offset: Annotated[float, typer.Option(help="Kalibr timeshift_cam_imu \\[s]: t_imu = t_cam + offset.")] = 0.012,
    misalignment: Annotated[float, typer.Option(help="Camera mount misalignment \\[deg].")] = 1.5,
    truth: Annotated[Optional[bool], typer.Option("--truth/--no-truth", help="Record ground-truth poses (default: flight yes, static no).")] = None,
    altitude: Annotated[float, typer.Option(help="Survey altitude \\[m].")] = 30.0,
    speed: Annotated[float, typer.Option(help="Survey speed \\[m/s].")] = 5.0,
    drop_rate: Annotated[float, typer.Option(help="Fraction of IMU samples missing from the log.")] = 0.0,
    dynamics: Annotated[str, typer.Option(help="Flight dynamics: coupled (multirotor survey, attitude from the thrust), "
                                               "independent (figure-eight, roll/pitch of their own), drag_wind "
                                               "(survey with rotor drag and gusty wind).")] = "coupled",
    ground: Annotated[str, typer.Option(help="Ground texture: natural, or grass (low-contrast lawn, paths, trees and "
                                             "their shadows).")] = "natural",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Write a simulated log with known truth (and [i]LOG.truth.json[/i] beside it, e.g. flight.mcap.truth.json)."""
    import dataclasses

    from pipeline.sim.simulate import SimConfig, simulate as run, truth_path_for
    from pipeline.sim.trajectory import SurveyPlan

    is_flight = kind is Kind.flight
    cfg = SimConfig(
        kind=kind.value, dynamics=dynamics, ground=ground, duration_s=duration, seed=seed, imu_rate_hz=imu_rate,
        imu_preset=imu_preset,
        imu_overrides=_parse_overrides(set_), imu_drop_rate=drop_rate,
        camera=is_flight if camera is None else camera, fps=fps, image_format=image, width=width, height=height,
        focal_px=focal, distortion=SimConfig.distortion if distortion else (0.0,) * 5,
        time_offset_s=time_offset, misalignment_deg=misalignment,
        truth=is_flight if truth is None else truth,
        plan=dataclasses.replace(SurveyPlan(), altitude_m=altitude, speed_m_s=speed),
    )
    with _progress(quiet, f"simulating {kind.value} -> {output}") as advance:
        truth_doc = run(cfg, output, format.value if format else None, compression, progress=advance)
    counts = ", ".join(f"{k} {v}" for k, v in truth_doc["message_counts"].items())
    out.print(f"wrote {output} ({truth_doc['format']}, {duration:g} s: {counts})")
    out.print(f"truth {truth_path_for(output)}")


@app.command(epilog="""[b]Examples[/b]

  flightfuse inspect data/flight.mcap

  flightfuse inspect data/flight_ros2/

  flightfuse inspect damaged.bag      # a truncated or unindexed bag: what could still be read
""")
def inspect(log: Annotated[Path, typer.Argument(help="An MCAP file, a ROS 1 bag, a ROS 2 bag directory, a .db3 file or a PX4 ULog (.ulg).")]) -> None:
    """Summarise a log like [i]rosbag info[/i]: topics, types, counts, rates, gaps and time span."""
    from pipeline.formats.summary import summarize

    s = summarize(log)
    out.print(f"[b]path[/b]      {s.path}")
    out.print(f"[b]format[/b]    {s.format}{'  [red](truncated)[/red]' if s.truncated else ''}"
              f"{'' if s.indexed else '  (no index / summary)'}")
    out.print(f"[b]size[/b]      {s.size_bytes / 1e6:.1f} MB")
    out.print(f"[b]duration[/b]  {s.duration_s:.3f} s")
    out.print(f"[b]start[/b]     {s.start_ns} ns")
    out.print(f"[b]end[/b]       {s.end_ns} ns")
    table = Table(show_header=True, header_style="bold")
    for col in ("topic", "type", "messages", "declared", "rate [Hz]", "gaps", "largest gap [s]"):
        table.add_column(col, justify="left" if col in ("topic", "type") else "right")
    for t in s.topics:
        table.add_row(t.topic, t.msgtype, str(t.count), "-" if t.declared is None else str(t.declared),
                      f"{t.rate_hz:.2f}", str(t.gaps), f"{t.largest_gap_s:.3f}")
    out.print(table)
    for w in s.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}", highlight=False, soft_wrap=True)
    if s.truncated:
        console.print("[yellow]warning:[/yellow] the log is truncated; counts are what the complete part holds",
                      highlight=False)


@app.command(epilog="""[b]Examples[/b]

  flightfuse ingest data/flight.mcap -o out/flight

  flightfuse ingest recording.bag -o out/rec --imu-topic /mavros/imu/data_raw --camera-topic /cam/image_raw

  flightfuse ingest bag_dir/ -o out/b --camchain camchain-imucam.yaml

  flightfuse ingest flight.ulg -o out/px4 --imu-instance 1   # a PX4 log, the second raw IMU
""")
def ingest(
    log: Annotated[Path, typer.Argument(help="An MCAP file, a ROS 1 bag, a ROS 2 bag directory, a .db3 file or a PX4 ULog (.ulg).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The per-flight folder to write.")],
    imu_topic: Annotated[Optional[str], typer.Option(help="IMU topic (default: found by type sensor_msgs/Imu).")] = None,
    camera_topic: Annotated[Optional[str], typer.Option(help="Image or CompressedImage topic (default: by type).")] = None,
    truth_topic: Annotated[Optional[str], typer.Option(help="Ground truth: PoseStamped, PoseWithCovarianceStamped, TransformStamped, TFMessage or Odometry.")] = None,
    camchain: Annotated[Optional[Path], typer.Option(help="Kalibr camchain.yaml: intrinsics, T_cam_imu, timeshift_cam_imu.")] = None,
    imu_instance: Annotated[Optional[int], typer.Option(help="PX4 ULog: the raw sensor_gyro/sensor_accel instance (multi_id) to take (default: the fastest IMU source).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar, no warnings.")] = False,
) -> None:
    """Normalise a log into imu.parquet, frames.parquet, camera.yaml, truth.parquet and meta.json
    (a PX4 ULog also gives px4_attitude.parquet, PX4's own estimate)."""
    from pipeline.formats.ingest import ingest as run

    warnings: list[str] = []
    with _progress(quiet, f"ingesting {log}") as advance:
        meta = run(log, output, imu_topic, camera_topic, truth_topic, camchain, progress=advance, warn=warnings.append,
                   imu_instance=imu_instance)
    if not quiet:
        for w in warnings:
            console.print(f"[yellow]warning:[/yellow] {w}", highlight=False, soft_wrap=True)
    imu = meta["imu"]
    out.print(f"imu      {imu['count']} samples at {imu.get('rate_hz', 0):.1f} Hz from {imu['topic']} ({imu['clock']} clock)"
              f", {imu.get('gaps', 0)} gaps, {imu['duplicates']} duplicates, {imu['out_of_order']} out of order")
    if meta["camera"]:
        cam = meta["camera"]
        out.print(f"frames   {cam['frames']} at {cam['rate_hz']:.1f} Hz from {cam['topic']} ({cam['clock']} clock)")
    if meta["truth"]:
        out.print(f"truth    {meta['truth']['count']} poses from {meta['truth']['topic']}")
    if meta.get("px4_attitude"):
        out.print(f"px4      {meta['px4_attitude']['count']} attitudes from {meta['px4_attitude']['topic']} (PX4's estimate)")
    out.print(f"wrote    {output}/")


@app.command(epilog="""[b]Examples[/b]

  flightfuse allan data/flights/static -o out/calib        # an ingested per-flight folder

  flightfuse allan static_calibration.bag -o out/calib      # a log: ingested on the way

  flightfuse allan flight.mcap -o out/calib --min-static 30 # a flight's motionless start and end
""")
def allan(
    source: Annotated[Path, typer.Argument(help="A per-flight folder (with imu.parquet) or a log file/bag.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder for the calibration outputs.")],
    taus: Annotated[int, typer.Option(help="Number of log-spaced averaging times.")] = 100,
    min_segment: Annotated[float, typer.Option(help="Shortest static segment used \\[s].")] = 10.0,
    min_static: Annotated[float, typer.Option(help="Least total static time accepted \\[s].")] = 60.0,
) -> None:
    """Allan deviation of the static segments, five-term noise fit, Kalibr imu.yaml and allan.png."""
    from stages.allan import run_allan

    noise = run_allan(source, output, taus=taus, min_segment_s=min_segment, min_static_s=min_static)
    out.print(f"static   {noise['static_seconds']:.0f} s in {noise['segments']} segment(s) at {noise['rate_hz']:.1f} Hz")
    for note in noise["notes"]:
        console.print(f"[yellow]note:[/yellow] {note}", highlight=False)
    table = Table(show_header=True, header_style="bold")
    for col in ("sensor", "axis", "N (white)", "B (bias inst.)", "K (rate RW)", "tau_min [s]"):
        table.add_column(col)
    for sensor in ("gyro", "accel"):
        for axis, e in noise[sensor]["axes"].items():
            def fmt(term):
                t = e[term]
                return f"{t['value']:.3g}" if t["resolved"] else f"< {t['upper_bound']:.2g}"
            table.add_row(sensor, axis, fmt("white"), fmt("bias_instability"), fmt("rate_random_walk"),
                          f"{e['classical']['tau_min_s']:.3g}")
    out.print(table)
    out.print(f"wrote    {output}/ (allan.parquet, imu_noise.yaml, kalibr_imu.yaml, allan.png, static_segments.parquet)")


@app.command(epilog="""[b]Examples[/b]

  flightfuse flow data/flights/flight                  # after flightfuse ingest

  flightfuse flow out/f --time-offset camchain         # keep camera.yaml's timeshift_cam_imu

  flightfuse flow out/f --time-offset 0.012            # a known offset [s]
""")
def flow(
    flight: Annotated[Path, typer.Argument(help="A per-flight folder with frames.parquet, camera.yaml and imu.parquet.")],
    time_offset: Annotated[str, typer.Option(help="auto (estimate from the data), camchain, or seconds.")] = "auto",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Optical flow to body-frame rotations between frames, and the ground's normal over keyframe baselines:
    flow.parquet and keyframes.parquet (their quality plot: flightfuse report)."""
    from stages.flow import run_flow

    offset: str | float = time_offset
    if time_offset not in ("auto", "camchain"):
        try:
            offset = float(time_offset)
        except ValueError:
            raise FlightfuseError(f"--time-offset takes auto, camchain or seconds, not {time_offset!r}") from None
    s = run_flow(flight, offset)
    out.print(f"pairs    {s['pairs']}, ok {s['ok']} ({100 * s['ok'] / max(s['pairs'], 1):.0f} %)")
    est = s["time_offset_estimate_s"]
    out.print(f"offset   {s['time_offset_s'] * 1e3:.2f} ms applied ({s['time_offset_source']})"
              + (f"; estimate {est * 1e3:.2f} ± {(s['time_offset_estimate_sigma_s'] or 0) * 1e3:.2f} ms" if est is not None else ""))
    out.print(f"wrote    {flight}/flow.parquet, keyframes.parquet (the quality plot: flightfuse report)")


@app.command(epilog="""[b]Examples[/b]

  flightfuse fuse data/flights/flight --noise data/calib/imu_noise.yaml

  flightfuse fuse out/f --noise kalibr_imu.yaml

  flightfuse fuse out/f --noise-from-datasheet bmi088

  flightfuse fuse out/f --gyro-noise-density 2e-4 --gyro-random-walk 3e-6

  flightfuse fuse out/f                 (noise from the flight's own motionless parts)

Noise sources, first given wins: --noise, --noise-from-datasheet, explicit values, the flight's static
segments. metrics.json names the one used and flags every value that was not measured.
""")
def fuse(
    flight: Annotated[Path, typer.Argument(help="A per-flight folder (imu.parquet; flow.parquet and truth.parquet if present).")],
    noise: Annotated[Optional[Path], typer.Option(help="imu_noise.yaml from flightfuse allan, or a Kalibr imu.yaml (flat or imu0:).")] = None,
    noise_from_datasheet: DatasheetOption = None,
    gyro_noise_density: GyroWhiteOption = None,
    gyro_random_walk: GyroRandomWalkOption = None,
    gyro_bias_instability: GyroBiasInstabilityOption = None,
    flow_dir: Annotated[Optional[Path], typer.Option("--flow", help="Folder holding flow.parquet (default: FLIGHT; "
                                                     "in the DVC layout data/flow/NAME).")] = None,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="Where attitude.parquet and metrics.json "
                                                   "go (default: FLIGHT).")] = None,
) -> None:
    """Re-run the attitude estimators (gyro only, AHRS, fused with flow and its smoothed solution,
    peers): attitude.parquet, metrics.json."""
    from stages.fuse import run_fuse

    values = _noise_values(gyro_noise_density, gyro_random_walk, gyro_bias_instability)
    if flow_dir is not None and not (flow_dir / "flow.parquet").is_file():
        raise FlightfuseError(f"{flow_dir}: no flow.parquet (run flightfuse flow first)")
    r = run_fuse(flight, noise, datasheet=noise_from_datasheet, values=values, flow_dir=flow_dir, out_dir=output)
    out.print(f"noise    {r['noise']['source']}: {r['noise_source']}")
    for f in r["noise"]["flags"] + r["noise"]["notes"]:
        console.print(f"[yellow]noise:[/yellow] {f}", highlight=False)
    out.print(f"heading  from {r['initialisation']['heading']}; still start {r['initialisation']['static_start_s']:.1f} s")
    if r["estimators"]:
        table = Table(show_header=True, header_style="bold")
        for col in ("estimator", "roll", "pitch", "yaw", "tilt", "total", "max total", "NEES in 95 %"):
            table.add_column(col, justify="right")
        for name, m in r["estimators"].items():
            e = m["rmse_deg"]
            nees = m.get("nees_inside_95")
            table.add_row(name, f"{e['roll']:.3f}", f"{e['pitch']:.3f}", f"{e['yaw']:.3f}", f"{e.get('tilt', float('nan')):.3f}",
                          f"{e['total']:.3f}",
                          f"{m['max_deg']['total']:.3f}", "-" if nees is None else f"{100 * nees:.0f} %")
        out.print("RMSE against truth \\[deg]:")
        out.print(table)
    for n in r.get("notes", []):
        console.print(f"[yellow]note:[/yellow] {n}", highlight=False)
    out.print(f"wrote    {output or flight}/attitude.parquet, metrics.json")


def _calibrate_into(output: Path, calibration: Path | None, noise: Path | None, announce: bool):
    """With a calibration log: Allan-calibrate it into OUTPUT/calib and use its imu_noise.yaml.
    Returns (noise file, calibration folder or None)."""
    if calibration is None:
        return noise, None
    from stages.flight import calibrate_log

    if announce:
        console.print(f"calibrating {calibration} (Allan variance)", highlight=False)
    return calibrate_log(calibration, output / "calib"), output / "calib"


def _noise_values(gyro_noise_density, gyro_random_walk, gyro_bias_instability) -> dict:
    if gyro_noise_density is not None:
        return {"gyro_noise_density": gyro_noise_density, "gyro_random_walk": gyro_random_walk,
                "gyro_bias_instability": gyro_bias_instability}
    if gyro_random_walk is not None or gyro_bias_instability is not None:
        raise FlightfuseError("explicit noise values need at least --gyro-noise-density")
    return {}


def _metrics_table(rows: list[dict]) -> Table:
    found = {k.removeprefix("rmse_total_") for r in rows for k in r if k.startswith("rmse_total_")}
    from pipeline.estimation.fuse import ESTIMATORS as order
    ests = [e for e in order if e in found] + sorted(found - set(order))
    table = Table(show_header=True, header_style="bold")
    table.add_column("flight", justify="left")
    for e in ests:
        table.add_column(f"{e} \\[deg]", justify="right")
    table.add_column("noise", justify="left")
    for r in rows:
        table.add_row(r["flight"], *[("-" if r.get(f"rmse_total_{e}") is None else f"{r[f'rmse_total_{e}']:.3f}") for e in ests],
                      str(r.get("noise_source")))
    return table


@app.command(epilog="""[b]Examples[/b]

  flightfuse run data/sample/flight.mcap -o out/flight --calibration data/sample/static.mcap

  flightfuse run flight.bag -o out/f --noise kalibr_imu.yaml

  flightfuse run flight.bag -o out/f                 (noise from the flight's own still parts)

Writes every stage's files into OUT: imu.parquet, frames.parquet, camera.yaml, truth.parquet,
meta.json, flow.parquet, attitude.parquet, metrics.json, report.html (+ PNGs), trajectory.tum,
attitude.mcap; with --calibration also calib/ (allan.png, imu_noise.yaml, kalibr_imu.yaml).
""")
def run(
    log: Annotated[Path, typer.Argument(help="A flight log (.mcap, .bag, ROS 2 bag directory, .db3).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder for every output of this flight.")],
    calibration: Annotated[Optional[Path], typer.Option(help="A static calibration log: Allan-calibrate it first and use its noise model.")] = None,
    noise: Annotated[Optional[Path], typer.Option(help="imu_noise.yaml or a Kalibr imu.yaml.")] = None,
    noise_from_datasheet: DatasheetOption = None,
    gyro_noise_density: GyroWhiteOption = None,
    gyro_random_walk: GyroRandomWalkOption = None,
    gyro_bias_instability: GyroBiasInstabilityOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")] = False,
) -> None:
    """All stages for one flight: ingest, (calibration,) flow, fuse, report."""
    from stages.flight import process_flight

    if calibration is not None and noise is not None:
        raise FlightfuseError("give --calibration or --noise, not both")
    values = _noise_values(gyro_noise_density, gyro_random_walk, gyro_bias_instability)
    noise, calib_dir = _calibrate_into(output, calibration, noise, announce=not quiet)
    say = (lambda stage: None) if quiet else (lambda stage: console.print(f"{stage} ...", highlight=False))
    row = process_flight(log, output, noise, noise_from_datasheet, values, calib_dir=calib_dir, progress=say)
    if not quiet:
        out.print(_metrics_table([row]))
        out.print(f"report   {output}/report.html")
        out.print("seconds  " + ", ".join(f"{k.removesuffix('_s')} {row[k]:.1f}" for k in ("ingest_s", "flow_s", "fuse_s", "report_s") if k in row))


@app.command(epilog="""[b]Examples[/b]

  flightfuse batch logs/*.mcap -o out --calibration static.mcap

  flightfuse batch logs/*.bag -o out --noise imu_noise.yaml --executor dask://scheduler:8786

  DASK_SCHEDULER_ADDRESS=tcp://10.0.0.5:8786 flightfuse batch logs/*.mcap -o out

Each flight goes to OUT/NAME/ (NAME: the log's file name without its suffix); OUT/summary.parquet,
OUT/index.html and a printed table hold every flight's metrics. A failed flight is reported and the
others complete. Exit code 0: all flights done; 3: some failed; 2: bad arguments.
""")
def batch(
    logs: Annotated[list[Path], typer.Argument(help="Flight logs.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Root folder: one sub-folder per flight.")],
    calibration: Annotated[Optional[Path], typer.Option(help="A static calibration log shared by all flights.")] = None,
    noise: Annotated[Optional[Path], typer.Option(help="imu_noise.yaml or a Kalibr imu.yaml shared by all flights.")] = None,
    noise_from_datasheet: DatasheetOption = None,
    executor: Annotated[Optional[str], typer.Option(help="local (process pool, default) | dask (local cluster) | dask://HOST:PORT.")] = None,
    workers: Annotated[Optional[int], typer.Option(help="Worker processes (default: one per core).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")] = False,
) -> None:
    """Many flights in parallel (process pool or Dask), then a summary table and a batch report."""
    from concurrent.futures import as_completed

    from pipeline.executor import describe
    from pipeline.executor import executor as make_executor
    from stages.flight import process_flight
    from stages.report import write_batch_report

    if calibration is not None and noise is not None:
        raise FlightfuseError("give --calibration or --noise, not both")
    names = [p.name.split(".")[0] or p.name for p in logs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise FlightfuseError(f"several logs would share an output folder: {', '.join(dupes)} (rename them)")
    noise, calib_dir = _calibrate_into(output, calibration, noise, announce=False)
    rows, failures = [], []
    with make_executor(executor, workers) as pool, _progress(quiet, f"{len(logs)} flights on {describe(executor)}") as bar:
        futures = {pool.submit(process_flight, str(log), str(output / name), str(noise) if noise else None,
                               noise_from_datasheet, None, "auto", str(calib_dir) if calib_dir else None): name
                   for log, name in zip(logs, names)}
        for i, fut in enumerate(as_completed(futures), 1):
            name = futures[fut]
            try:
                rows.append(fut.result())
            except Exception as exc:  # a failed flight is reported; the others go on
                msg = str(exc) if isinstance(exc, FlightfuseError) else f"{type(exc).__name__}: {exc}"
                failures.append((name, msg))
                console.print(f"[red]failed:[/red] {name}: {msg}", highlight=False, soft_wrap=True)
            bar(i / len(futures))
    rows.sort(key=lambda r: r["flight"])
    write_batch_report(output, rows, failures)
    if not quiet:
        out.print(_metrics_table(rows))
    out.print(f"{len(rows)} of {len(logs)} flight(s) done, {len(failures)} failed; summary {output}/summary.parquet, "
              f"report {output}/index.html")
    if failures:
        raise typer.Exit(3)


@app.command(epilog="""[b]Example[/b]

  flightfuse report out/flight
""")
def report(
    flight: Annotated[Path, typer.Argument(help="A folder with attitude.parquet and metrics.json (and the flight's files).")],
    calib: Annotated[Optional[Path], typer.Option(help="A calibration folder whose allan.png goes into the report.")] = None,
) -> None:
    """(Re)draw the report of a flight from its saved results: report.html, PNGs, TUM and MCAP exports."""
    from stages.report import run_report

    run_report(flight, calib_dir=calib)
    out.print(f"wrote    {flight}/report.html, attitude.png, error.png, bias.png, trajectory.tum, attitude.mcap")


class _progress:
    """A rich progress bar for one long step, or nothing with --quiet."""

    def __init__(self, quiet: bool, label: str) -> None:
        self.quiet = quiet
        self.label = label

    def __enter__(self):
        self.quiet = self.quiet or not console.is_terminal  # no bar in pipes and CI logs
        if self.quiet:
            return lambda fraction: None
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self._p = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                           TimeElapsedColumn(), console=console, transient=True)
        self._p.start()
        task = self._p.add_task(self.label, total=1.0)
        return lambda fraction: self._p.update(task, completed=fraction)

    def __exit__(self, *exc) -> None:
        if not self.quiet:
            self._p.stop()


def main() -> None:
    """Console entry point: user errors become one line on stderr and a non-zero exit code."""
    try:
        rc = app(standalone_mode=False)  # click returns the code of a typer.Exit in this mode
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except FlightfuseError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        console.print("[red]interrupted[/red]")
        sys.exit(130)
    except (typer.Exit, SystemExit) as exc:
        code = getattr(exc, "exit_code", getattr(exc, "code", 0))
        sys.exit(code)
    except Exception as exc:  # the promise is one clear line, never a traceback (FLIGHTFUSE_DEBUG=1 shows it)
        if os.environ.get("FLIGHTFUSE_DEBUG"):
            raise
        # Usage errors from typer's (vendored) click: they know how to print themselves.
        if hasattr(exc, "show") and hasattr(exc, "exit_code"):
            exc.show()
            sys.exit(exc.exit_code)
        if type(exc).__name__ == "Abort":
            sys.exit(1)
        console.print(f"[red]error:[/red] {type(exc).__name__}: {exc}", highlight=False, soft_wrap=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
