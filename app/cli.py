"""The ``hordewatch`` command: serve, worker, demo, migrate, calibrate, reproduce."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from pathlib import Path

# Before numpy loads: each learner thread runs small matrix products (the Kanerva coder's
# 1 x n_sensors x n_prototypes), where a BLAS thread pool per call only oversubscribes the
# cores and spins. Measured at the paper's size: 6 ms per reading with OpenBLAS's threads,
# 1 ms without. A per-element dot product is the same either way, so results do not change.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

from pydantic import ValidationError

from app.config import Settings, describe_settings_error, get_settings
from engine.datasets import add_dialect_arguments


def _ensure_admin_token(settings: Settings) -> None:
    """Without HORDEWATCH_ADMIN_TOKEN, generate one into a file only the owner can read."""
    if settings.admin_token is not None or settings.admin_token_file.is_file():
        return
    from app.security import new_token

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(settings.admin_token_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, "w") as handle:
        handle.write(new_token() + "\n")
    print(f"hordewatch: generated an admin token in {settings.admin_token_file}", file=sys.stderr)


#: WebSocket per-message compression (permessage-deflate) is not offered: a device compressing each
#: 2 KB JSON frame of 108 sensors spends about 170 us of CPU on it (the server 15-30 us inflating and
#: deflating its acks) to halve the bytes; at 4 readings/s over a LAN the bytes are cheap.
WS_PER_MESSAGE_DEFLATE = False


def _uvicorn_config(settings: Settings, access_log: bool = True):
    import uvicorn

    from app.main import create_app

    return uvicorn.Config(create_app(settings), host=settings.host, port=settings.port,
                          log_level=settings.log_level, ws_max_size=settings.ws_protocol_max_bytes,
                          ws_ping_interval=settings.ws_ping_interval_seconds,
                          ws_ping_timeout=settings.ws_ping_timeout_seconds,
                          ws_per_message_deflate=WS_PER_MESSAGE_DEFLATE,
                          access_log=access_log, lifespan="on", timeout_graceful_shutdown=30)


def _migrate(settings: Settings) -> None:
    from app.migrations import upgrade

    if not settings.database_url:  # the default SQLite file lives in the data folder: make it
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.resolved_database_url)


def cmd_serve(args: argparse.Namespace) -> None:
    overrides = {key: value for key, value in (("host", args.host), ("port", args.port)) if value is not None}
    settings = Settings(**overrides) if overrides else get_settings()
    _ensure_admin_token(settings)
    _migrate(settings)
    from app.fleet.supervisor import LocalWorkers, local_worker_count, local_worker_niceness, worker_environment
    from app.ops.collector import freeze_startup_objects
    from app.ops.shutdown import GracefulServer

    workers = None
    setting = settings.local_workers
    if settings.resolved_database_url.startswith("sqlite") and setting != 0 and settings.learners == "in-process":
        count = local_worker_count(None if setting == "auto" else setting)
        settings = settings.model_copy(update={"learners": "external"})
        niceness = local_worker_niceness(settings.worker_niceness, count)
        workers = LocalWorkers(count, worker_environment(dict(os.environ), settings.resolved_database_url, niceness),
                               settings.worker_stop_seconds)
        workers.start()
    try:
        config = _uvicorn_config(settings)
        if settings.learners == "in-process":
            from app.learning.pool import warm_up_engine

            warm_up_engine()  # before the freeze, so that the compiled engine is frozen too (again at start: 3 ms)
        freeze_startup_objects()
        # The workers stop after the app (its log writer has stored all it acknowledged), inside
        # the server's shutdown: uvicorn re-raises a SIGTERM once run() returns.
        GracefulServer(config, config.app, settings.shutdown_drain_seconds,
                       after_shutdown=workers.stop if workers is not None else None).run()
    finally:
        if workers is not None:  # a failed start, or a shutdown that did not get that far
            workers.stop()


def cmd_worker(args: argparse.Namespace) -> None:
    """Learn the devices this process holds leases on, until SIGTERM (app.fleet.worker)."""
    from app.database import make_engine
    from app.fleet.worker import run_worker
    from app.migrations import current_revision, head_revision
    from app.ops.logging import configure_logging

    settings = get_settings()
    configure_logging(settings.log_level, settings.log_format, ())
    engine = make_engine(settings)
    try:
        found, head = current_revision(engine), head_revision()
    finally:
        engine.dispose()
    if found != head:  # the server migrates; a worker never changes the schema
        raise SystemExit(f"hordewatch worker: the database schema is at revision {found}, the code needs {head}: "
                         "run `hordewatch migrate` (or start `hordewatch serve` first)")
    from app.ops.stages import start_dump_from_environment

    start_dump_from_environment("worker")  # the benchmarks' per-stage costs (nothing unless asked)
    run_worker(settings)


def cmd_migrate(args: argparse.Namespace) -> None:
    from app.migrations import downgrade, upgrade

    settings = get_settings()
    if args.downgrade:
        downgrade(settings.resolved_database_url, args.downgrade)
    else:
        upgrade(settings.resolved_database_url, args.revision)


class AlertAnnouncer:
    """What the demo prints of its device's alerts: each one firing, then resolved, once.

    ``poll(http)`` reads the device's firing and resolved alerts through the REST API (an
    admin ``httpx.AsyncClient``) and calls ``say`` with a line per change since the last poll.
    Alerts resolved before the first poll are not told of; those firing then are.
    """

    def __init__(self, device_id: int, say):
        self.device_id = device_id
        self.say = say
        self.told_firing: set[int] = set()
        self.told_resolved: set[int] = set()
        self.first = True

    @staticmethod
    def _describe(alert: dict) -> str:
        statistic = (f"statistic {alert['statistic']:.3g}, threshold {alert['threshold']:.3g}"
                     if alert["kind"] != "no_data" else f"silent for {alert['statistic']:.0f} s")
        return f"alert {alert['id']} ({alert['severity']}): {alert['summary']} ({statistic})"

    async def poll(self, http) -> None:
        response = await http.get("/api/alerts", params={"device_id": self.device_id, "state": ["firing", "resolved"],
                                                         "sort": "started_at", "order": "desc", "limit": 100})
        response.raise_for_status()
        alerts = sorted(response.json()["items"], key=lambda alert: alert["id"])
        for alert in alerts:
            alert_id = alert["id"]
            if alert["state"] == "firing" and alert_id not in self.told_firing:
                self.told_firing.add(alert_id)
                self.say(f"  !!! ALERT FIRING: {self._describe(alert)}")
            elif alert["state"] == "resolved" and alert_id not in self.told_resolved:
                self.told_resolved.add(alert_id)
                if self.first and alert_id not in self.told_firing:
                    continue  # resolved before the demo (re)started
                if alert_id in self.told_firing:
                    self.say(f"  ... ALERT RESOLVED: alert {alert_id} ({alert['summary']})")
                elif alert["fired_at"] is not None:  # fired and resolved between two polls
                    self.told_firing.add(alert_id)
                    self.say(f"  !!! ALERT FIRED AND RESOLVED: {self._describe(alert)}")
        self.first = False

    async def run(self, http, every_seconds: float = 2.0) -> None:
        failing = False
        while True:
            try:
                await self.poll(http)
                failing = False
            except Exception as error:  # the server may be busy or stopping: say so once, go on
                if not failing:
                    self.say(f"  (could not read the alerts: {type(error).__name__}: {error})")
                failing = True
            await asyncio.sleep(every_seconds)


def cmd_demo(args: argparse.Namespace) -> None:
    # The demo's console is for its announcements: no access-log line per dashboard call
    # (the access log is off, see _demo) and uvicorn's connection notices only if asked for
    # with HORDEWATCH_LOG_LEVEL.
    log_level = {} if os.environ.get("HORDEWATCH_LOG_LEVEL") else {"log_level": "warning"}
    settings = Settings(data_dir=Path(args.data_dir), database_url=None, port=args.port, host=args.host,
                        **log_level)
    _ensure_admin_token(settings)
    _migrate(settings)
    try:
        asyncio.run(_demo(settings, args))
    except KeyboardInterrupt:
        pass
    print("hordewatch demo stopped; its data stays in", settings.data_dir.resolve())


async def _demo(settings: Settings, args: argparse.Namespace) -> None:
    import httpx
    import uvicorn

    from app.runtime import resolve_admin_token
    from app.simulator import stream_simulated_mpl

    server = uvicorn.Server(_uvicorn_config(settings, access_log=False))
    serving = asyncio.create_task(server.serve())
    while not server.started:
        if serving.done():
            return serving.result()
        await asyncio.sleep(0.05)
    base = f"http://{settings.host}:{settings.port}"
    admin = {"Authorization": f"Bearer {resolve_admin_token(settings)}"}
    device_file = settings.data_dir / "demo-device.json"
    async with httpx.AsyncClient(base_url=base, headers=admin) as http:
        device = json.loads(device_file.read_text()) if device_file.is_file() else None
        if device is None or (await http.get(f"/api/devices/{device['id']}")).status_code != 200:
            response = await http.post("/api/devices", json={"name": f"simulated-mpl-{os.getpid()}",
                                                              "sensor_spec": "mpl-v3"})
            response.raise_for_status()
            created = response.json()
            device = {"id": created["id"], "token": created["ingest_token"]}
            descriptor = os.open(device_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(descriptor, "w") as handle:
                json.dump(device, handle)
        status = (await http.get(f"/api/devices/{device['id']}")).json().get("status") or {}
    device_id = device["id"]
    # A restarted demo resumes after the last stored reading, perhaps past the baseline and the fault.
    resume_seq = (status.get("last_stored_seq") if status.get("last_stored_seq") is not None else -1) + 1
    print(f"""
hordewatch demo: a simulated Modular Prosthetic Limb (108 sensors) streams into device {device_id}
  dashboard        {base}/  (sign in with the admin token below)
  API docs         {base}/docs
  device           {base}/api/devices/{device_id}
  model            {base}/api/devices/{device_id}/model
  predictions      {base}/api/devices/{device_id}/predictions?sensor=elbow_position
  step sizes       {base}/api/devices/{device_id}/step-size-snapshots?newest_first=true&limit=1
  ingest socket    ws://{settings.host}:{settings.port}/ws/devices/{device_id}/ingest
The API wants 'Authorization: Bearer <admin token>'; the token is in {settings.admin_token_file.resolve()}
(in /docs: Authorize). Data folder: {settings.data_dir.resolve()}. Ctrl-C stops.
""", flush=True)
    ws_url = f"ws://{settings.host}:{settings.port}/ws/devices/{device_id}/ingest"

    baseline_seq = settings.baseline_warmup_steps + settings.baseline_span_steps
    fault = None
    if args.fault == "broken-elbow":
        from engine.faults import Broken

        fault_seq = baseline_seq + args.fault_after
        fault = Broken.relative_to_range("elbow", start=fault_seq, seed=args.seed)
    if fault is not None and resume_seq > fault_seq:
        print(f"""The demo resumes at reading {resume_seq}, past the baseline (reading {baseline_seq}) and the fault:
the elbow sensors have been broken since reading {fault_seq} (noise over 3x their range), and stay broken.
Alerts are at {base}/api/alerts (and on the dashboard). A fresh demo: --data-dir <new folder>, or --fault none.
""", flush=True)
    elif resume_seq > baseline_seq:
        print(f"The demo resumes at reading {resume_seq}, past the baseline (reading {baseline_seq}), at "
              f"{args.speed:g}x real time" + (f"; the elbow sensors break at reading {fault_seq}." if fault else
                                            "; no fault injected."), flush=True)
    elif fault is not None:
        print(f"""The demo fast-forwards through the first {baseline_seq} readings (~{baseline_seq * 0.265 / 60:.0f} min
of robot time): the warm-up and the healthy baseline. Then it streams at {args.speed:g}x real time and, at reading
{fault_seq} (~{args.fault_after * 0.265 / args.speed:.0f} s later), BREAKS THE ELBOW SENSORS (noise over 3x their range):
watch a 'falling' alert fire at {base}/api/alerts (or on the dashboard) a few minutes after.
Switch it off with --fault none.
""", flush=True)
    else:
        print(f"Fast-forwarding through the first {baseline_seq} readings (warm-up and baseline); no fault injected.",
              flush=True)
    print("The console tells each alert of this device as it fires and as it resolves.", flush=True)
    announced = set()

    def progress(seq, client) -> None:
        if seq % 500 == 0 or (seq >= baseline_seq and seq % 100 == 0):
            print(f"  streamed seq {seq}, acknowledged up to {client.acked_seq}", flush=True)
        if seq == baseline_seq and "baseline" not in announced:
            announced.add("baseline")
            print(f"  reached reading {seq}: the baseline is captured as the learner gets here "
                  f"({base}/api/devices/{device_id}/baseline-status); now {args.speed:g}x real time", flush=True)
        if fault is not None and seq == fault.start and "fault" not in announced:
            announced.add("fault")
            print(f"  >>> reading {seq}: the elbow sensors are broken from now on", flush=True)

    streaming = asyncio.create_task(stream_simulated_mpl(ws_url, device["token"], seed=args.seed,
                                                         speed=args.speed, on_progress=progress,
                                                         fast_until_seq=baseline_seq, fault=fault))
    async with httpx.AsyncClient(base_url=base, headers=admin, timeout=30) as http:
        announcing = asyncio.create_task(AlertAnnouncer(device_id, lambda line: print(line, flush=True)).run(http))
        await asyncio.wait({serving, streaming}, return_when=asyncio.FIRST_COMPLETED)
        for task in (streaming, announcing):
            task.cancel()
        await asyncio.gather(streaming, announcing, return_exceptions=True)
    if not serving.done():
        server.should_exit = True
    await serving


#: The settings ``hordewatch calibrate`` learns with (besides the engine profile's, ``engine_*``).
CALIBRATE_SETTINGS = ("histogram_every_steps", "baseline_warmup_steps", "baseline_span_steps",
                      "detection_window_snapshots", "detection_attribution_ratio", "detection_critical_factor")


def settings_sources(settings: Settings, names) -> list[str]:
    """``name=value (source)`` for each setting: env (HORDEWATCH_*), file (.env) or default.

    ``calibrate`` learns with the server's settings as the environment gives them, so it says
    which it used and where each came from."""
    from dotenv import dotenv_values

    env_file = Path(".env")
    in_file = {key.upper() for key in dotenv_values(env_file)} if env_file.is_file() else set()
    environment = {key.upper() for key in os.environ}
    described = []
    for name in names:
        variable = f"HORDEWATCH_{name.upper()}"
        source = "env" if variable in environment else "file .env" if variable in in_file else "default"
        described.append(f"{name}={getattr(settings, name)} ({source})")
    return described


def ranges_from_data(streams, names) -> tuple[list[dict], list[str]]:
    """Each sensor's range from the recordings' minima and maxima (missing values left out),
    in the device registration's form (SensorSchema); a constant sensor's empty range is
    widened (the registration wants high > low) and said so."""
    import numpy as np

    for stream in streams[1:]:
        if stream.sensor_names != tuple(names):
            raise SystemExit(f"hordewatch calibrate: the recordings' columns differ ({list(names)[:5]}... and "
                             f"{list(stream.sensor_names)[:5]}...): ranges from data need the same sensors in each")
    values = np.concatenate([stream.values for stream in streams])
    present = ~np.isnan(values)
    notes, sensors = [], []
    for index, name in enumerate(names):
        column = values[present[:, index], index]
        if column.size == 0:
            raise SystemExit(f"hordewatch calibrate: sensor {name!r} has no value in the recordings: no range; "
                             "leave it out with --ignore")
        low, high = float(column.min()), float(column.max())
        if high <= low:
            half = abs(low) * 0.01 if low != 0 else 0.5
            notes.append(f"sensor {name!r} is constant ({low!r}) in the recordings: its range is widened to "
                         f"[{low - half!r}, {low + half!r}]; better declare its real range")
            low, high = low - half, low + half
        sensors.append({"name": name, "unit": "", "low": low, "high": high, "group": ""})
    return sensors, notes


def describe_recording(path: str, stream, max_gap_s: float | None) -> str:
    """One line on what was read: readings, sample period, gaps and missing values."""
    from engine.datasets import find_gaps, sample_period

    try:
        period = sample_period(stream.times)
        gaps = find_gaps(stream.times, max_gap_s)
    except ValueError:
        period, gaps = float("nan"), []
    missing = stream.missing_by_sensor()
    return (f"{path}: {stream.n_steps} readings of {stream.n_sensors} sensors, sample period {period:.4g} s, "
            f"{len(gaps)} gap(s)" + (": " + ", ".join(f"{gap.seconds:.0f} s before reading {gap.index}"
                                                     for gap in gaps[:5]) if gaps else "")
            + f"; {sum(missing.values())} missing value(s)"
            + (f" ({', '.join(f'{name} {count}' for name, count in list(missing.items())[:5])}"
               f"{', ...' if len(missing) > 5 else ''})" if missing else ""))


def cmd_calibrate(args: argparse.Namespace) -> None:
    from app.devices.specs import BUILTIN_SENSOR_SPECS
    from app.monitoring.calibration import CalibrationError, calibrate, settings_lines
    from engine.datasets import CsvFormatError, MissingValueHold, dialect_from_args, fill_missing, read_csv
    from engine.profile import PROFILE_FIELDS

    from app.config import engine_setting_name

    settings = get_settings()
    target_source = "default" if args.false_alarms_per_8h is None else "flag"
    target = 1.0 if args.false_alarms_per_8h is None else args.false_alarms_per_8h
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    try:
        dialect = dialect_from_args(args)
        streams = [read_csv(path, dialect) for path in args.data]
        for path, stream in zip(args.data, streams):
            say(describe_recording(path, stream, args.max_gap))
        if args.ranges_from_data:
            sensors, notes = ranges_from_data(streams, streams[0].sensor_names)
            for note in notes:
                say(f"note: {note}")
        else:
            sensors = BUILTIN_SENSOR_SPECS[args.sensor_spec]()
        # Missing values: each sensor's last reported value (before its first, the middle of
        # its range), a reading with none skipped (engine.datasets.MissingValueHold).
        filled = []
        for path, stream in zip(args.data, streams):
            if stream.missing_counts().any():
                names = [sensor["name"] for sensor in sensors]
                if list(stream.sensor_names) != names:  # calibrate() says how they differ
                    filled.append(stream)
                    continue
                stream, hold = fill_missing(stream, MissingValueHold([s["low"] for s in sensors],
                                                                     [s["high"] for s in sensors], names),
                                            args.max_gap)
                say(f"{path}: missing values held at each sensor's last reported value; "
                    f"{hold.skipped_readings} reading(s) with every sensor missing skipped")
            filled.append(stream)
        streams = filled
        engine_names = [engine_setting_name(spec.name) for spec in PROFILE_FIELDS]
        say("settings used: " + ", ".join(settings_sources(settings, [*engine_names, *CALIBRATE_SETTINGS]))
            + f"; false_alarms_per_8h={target:g} ({target_source})")
        say(f"learning {sum(stream.n_steps for stream in streams)} readings of {len(streams)} recording(s) "
            f"as the service would ({settings.engine_prototypes} prototypes) ...")
        tail = calibrate(streams, sensors, settings, target / 8)
    except (OSError, ValueError, CsvFormatError, CalibrationError) as error:
        raise SystemExit(f"hordewatch calibrate: {error}")
    print(f"# {tail.hours:.2f} h of healthy streaming after the baselines; healthy maximum "
          f"{tail.healthy_maximum:.3f}; target {target:g} false alarm(s) per 8 h.\n"
          "# Put these in the server's environment (or .env):")
    print("\n".join(settings_lines(tail)))
    if args.ranges_from_data:
        print("# The sensor ranges this calibration used (from the recordings' minima and maxima); register the "
              "device with exactly these" + (f" (saved in {args.save_ranges})" if args.save_ranges else
                                             " (--save-ranges FILE writes them as the registration's JSON)") + ":")
        for sensor in sensors:
            print(f"#   {sensor['name']}: low {sensor['low']!r}, high {sensor['high']!r}")
    if args.save_ranges:
        Path(args.save_ranges).write_text(json.dumps({"sensors": sensors}, indent=2) + "\n")
    if args.out:
        Path(args.out).write_text(json.dumps(tail.state_dict(), indent=2) + "\n")


def cmd_reproduce(args: argparse.Namespace, rest: list[str]) -> None:
    from engine.paper.cli import main as reproduce_main

    reproduce_main(rest)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hordewatch", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    serve = commands.add_parser("serve", help="migrate the database to head, then run the server")
    serve.add_argument("--host", default=None, help="default: HORDEWATCH_HOST or 127.0.0.1")
    serve.add_argument("--port", type=int, default=None, help="default: HORDEWATCH_PORT or 8000")

    demo = commands.add_parser("demo", help="the server on SQLite plus a simulated MPL device streaming into it")
    demo.add_argument("--data-dir", default="hordewatch-demo", help="data folder (default ./hordewatch-demo)")
    demo.add_argument("--host", default="127.0.0.1")
    demo.add_argument("--port", type=int, default=8000)
    demo.add_argument("--seed", type=int, default=0, help="seed of the simulated session")
    demo.add_argument("--speed", type=float, default=1.0,
                      help="times real time after the baseline (1: one reading per 0.265 s)")
    demo.add_argument("--fault", choices=["broken-elbow", "none"], default="broken-elbow",
                      help="fault injected after the baseline (default broken-elbow; none: a healthy robot)")
    demo.add_argument("--fault-after", type=int, default=300, metavar="READINGS",
                      help="readings after the baseline at which the fault starts (default 300, ~80 s)")

    commands.add_parser("worker", help="learn devices in this process, holding leases in the database (with "
                        "HORDEWATCH_LEARNERS=external on the servers); SIGTERM hands them back")

    migrate = commands.add_parser("migrate", help="bring the database schema to a revision (default head)")
    migrate.add_argument("--revision", default="head")
    migrate.add_argument("--downgrade", metavar="REVISION", help="downgrade to REVISION instead (e.g. base)")

    commands.add_parser("reproduce", help="reproduce the paper's experiments (engine.paper)",
                        add_help=False)

    calibrate = commands.add_parser(
        "calibrate", help="calibrate the detector's threshold on healthy recordings (CSV) of a robot")
    calibrate.add_argument("--data", nargs="+", required=True, metavar="CSV",
                           help="healthy recordings: a header of sensor names and a time column (see the "
                                "dialect flags below)")
    spec = calibrate.add_mutually_exclusive_group()
    spec.add_argument("--sensor-spec", default="mpl-v3", help="the sensors' ranges: a built-in spec (mpl-v3)")
    spec.add_argument("--ranges-from-data", action="store_true",
                      help="take each sensor's range from the recordings' minima and maxima instead (printed; "
                           "--save-ranges writes them)")
    calibrate.add_argument("--save-ranges", metavar="FILE",
                           help="write the sensor ranges used as JSON, {\"sensors\": [...]}: the device "
                                "registration's sensors (POST /api/devices)")
    calibrate.add_argument("--false-alarms-per-8h", type=float, default=None,
                           help="the target (default 1)")
    calibrate.add_argument("--max-gap", type=float, default=None, metavar="SECONDS",
                           help="a longer time step is a gap: reported, and no missing value is held across it "
                                "(default 10 x the sample period)")
    calibrate.add_argument("--out", help="also write the calibration as JSON here")
    add_dialect_arguments(calibrate)
    return parser


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "reproduce":
        return cmd_reproduce(argparse.Namespace(), argv[1:])
    args = build_parser().parse_args(argv)
    command = {"serve": cmd_serve, "migrate": cmd_migrate, "demo": cmd_demo, "calibrate": cmd_calibrate,
               "worker": cmd_worker}[args.command]
    try:
        command(args)
    except ValidationError as error:
        if error.title != Settings.__name__:
            raise
        # A refused HORDEWATCH_* setting: say which and why, not a traceback.
        raise SystemExit("hordewatch: invalid settings:\n" + describe_settings_error(error)) from None


if __name__ == "__main__":
    main()
