"""All of hordewatch's configuration: one pydantic-settings class, environment prefix HORDEWATCH_.

Every setting can be given as an environment variable ``HORDEWATCH_<NAME>`` (or in a
``.env`` file in the working directory). ``get_settings()`` reads them once per process.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (Field, SecretStr, ValidationError, ValidatorFunctionWrapHandler, create_model, field_validator,
                      model_validator)
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError
from pydantic_settings import BaseSettings, SettingsConfigDict

from engine.profile import PROFILE_FIELDS, EngineProfile, ProfileError, ProfileField

ENV_PREFIX = "HORDEWATCH_"


# --- the engine profile's settings, derived from engine.profile.PROFILE_FIELDS ------------------
# PROFILE_FIELDS is the one place the engine's defaults, bounds and meanings live. The settings
# below (HORDEWATCH_ENGINE_*) and the REST device profile and overrides (app/devices/schemas.py)
# are built from it with these helpers, so that a bound is never spelled twice.

def engine_setting_name(name: str) -> str:
    """The Settings field of a profile setting: ``engine_<name>`` (``lam`` is ``engine_lambda``)."""
    return "engine_lambda" if name == "lam" else f"engine_{name}"


def engine_env_name(name: str) -> str:
    """The environment variable of a profile setting, e.g. ``HORDEWATCH_ENGINE_LAMBDA`` for ``lam``."""
    return ENV_PREFIX + engine_setting_name(name).upper()


def profile_annotation(spec: ProfileField, optional: bool = False) -> Any:
    """The pydantic type of a profile setting: its type, a Literal of its choices, ``| None`` if optional."""
    annotation: Any = Literal[spec.choices] if spec.choices is not None else spec.type
    return annotation | None if optional or spec.optional else annotation


def profile_field_info(spec: ProfileField, default: Any = ..., description: str | None = None,
                       bounds: bool = True) -> FieldInfo:
    """A pydantic ``Field`` with the setting's description and (``bounds``) its bounds and finite floats."""
    extra = {**spec.bounds(), **({"allow_inf_nan": False} if spec.type is float else {})} if bounds else {}
    return Field(default, description=description or spec.description, **extra)


def _profile_settings_fields() -> dict[str, tuple[Any, FieldInfo]]:
    kept = "Of new devices; a device keeps the profile it was created with."
    return {engine_setting_name(spec.name): (profile_annotation(spec),
                                             profile_field_info(spec, spec.default, f"{spec.description} {kept}"))
            for spec in PROFILE_FIELDS}


#: ``engine_prototypes ... engine_seed``: the engine profile given to each new device, one field
#: per entry of PROFILE_FIELDS (their defaults, bounds and descriptions). The paper uses 30,000
#: prototypes and an active ratio of 0.032 (960 active). Its TIDBD state is 4 float64 arrays of
#: n_features x n_sensors: ~104 MB per MPL device, so every checkpoint writes ~104 MB. The default
#: keeps the paper's active ratio with 4,000 prototypes (~14 MB per checkpoint, ~8x less learning
#: time per reading).
EngineSettings = create_model("EngineSettings", __base__=BaseSettings, **_profile_settings_fields())
ENGINE_SETTINGS = tuple(engine_setting_name(spec.name) for spec in PROFILE_FIELDS)


# The step-size detector's calibration, from `python bench/detection.py` (see the README's
# "Detection" section): the threshold for 1 false alarm per 8 h of healthy streaming and the
# healthy tail it was read off, which gives alerts their p-values. Since the benchmark learns
# through the service's own pipeline and baseline policy (a 40-snapshot healthy sample, where
# its former copy took 41), it calibrates 7.96 where the copy gave 8.05.
DEFAULT_DETECTION_THRESHOLD = 7.96
DEFAULT_TAIL = {"level": 5.285, "scale": 1.086, "excursions_per_hour": 1.474, "snapshots_per_hour": 135.7}


def engine_default(function, parameter: str) -> Any:
    """The default of ``parameter`` in the engine's ``function`` (a constructor): the residual and
    reading-check settings take their defaults from the engine's signatures, defined there once."""
    import inspect

    default = inspect.signature(function).parameters[parameter].default
    if default is inspect.Parameter.empty:  # pragma: no cover - a programming error
        raise TypeError(f"{function.__qualname__}({parameter}) has no default")
    return default


def _detector_defaults() -> dict[str, Any]:
    from engine.monitoring import HordeMonitor, residuals_for
    from engine.reading_checks import ReadingChecks
    from engine.residuals import TDResidualMonitor

    residual = {name: engine_default(TDResidualMonitor, name)
                for name in ("min_coverage", "min_samples", "spread_floor", "min_relative_scale",
                             "spread_min_relative_scale", "flat_spread_ratio")}
    return {
        **{f"residual_{name}": value for name, value in residual.items()},
        "residual_window_seconds": engine_default(residuals_for, "window_s"),
        "residual_attribution_ratio": engine_default(residuals_for, "attribution_ratio"),
        "residual_threshold_margin": engine_default(HordeMonitor, "residual_margin"),
        "residual_threshold_floor": engine_default(HordeMonitor, "residual_floor"),
        "residual_settle_seconds": engine_default(HordeMonitor, "settle_s"),
        "residual_calibration_seconds": engine_default(HordeMonitor, "residual_calibration_s"),
        "reading_checks_stuck_floor_seconds": engine_default(ReadingChecks, "stuck_floor_s"),
        "reading_checks_stuck_factor": engine_default(ReadingChecks, "stuck_factor"),
        "reading_checks_missing_floor_seconds": engine_default(ReadingChecks, "missing_floor_s"),
        "reading_checks_missing_factor": engine_default(ReadingChecks, "missing_factor"),
    }


#: The residual monitor's and reading checks' defaults, as the engine defines them.
DETECTOR_DEFAULTS = _detector_defaults()


def _finite(default: float, *, description: str | None = None, **bounds: float) -> Any:
    """A float setting's ``Field`` that refuses inf and NaN besides what its ``bounds`` (ge, gt, le) refuse:
    without it ``HORDEWATCH_<NAME>=inf`` passes a ``gt=0`` bound (and means "never" where one allows it).
    Every float setting is one, but for those where inf is documented and tested to work
    (tests/test_settings_bounds.py's allow-list)."""
    return Field(default, **bounds, allow_inf_nan=False, description=description)


#: The upper bound of the waits and intervals with no tighter one: a day. Far below what their uses
#: take (threading.TIMEOUT_MAX, about 9.2e9 s, for Event.wait, Queue.get, Thread.join, select and socket
#: timeouts; timedelta's ~8.6e13 s), so that no accepted value can overflow where it is used.
MAX_WAIT_SECONDS = 86400.0
#: The narrowest step-size histogram bin (log10 units) the settings accept.
MIN_BIN_LOG10 = 1e-6


class Settings(EngineSettings):
    """Every setting of the service. The engine block (``engine_*``) is inherited from
    :data:`EngineSettings`, derived from ``engine.profile.PROFILE_FIELDS``."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_file=".env", extra="ignore")

    # --- where things live -------------------------------------------------------
    data_dir: Path = Field(
        Path("hordewatch-data"),
        description="Folder for the default SQLite database and generated secrets.",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL; default: sqlite:///<data_dir>/hordewatch.db. "
        "Postgres: postgresql+psycopg://user@host/db (postgresql:// gets the psycopg driver). "
        "An in-memory SQLite or another database is refused.",
    )
    sqlite_synchronous: Literal["OFF", "NORMAL", "FULL", "EXTRA"] = Field(
        "FULL",
        description="SQLite PRAGMA synchronous (WAL journal). FULL: an acknowledged reading "
        "survives power loss, not only a process kill.",
    )

    # --- HTTP server ---------------------------------------------------------------
    host: str = "127.0.0.1"
    port: int = 8000
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    # --- secrets ---------------------------------------------------------------------
    admin_token: SecretStr | None = Field(
        None,
        description="Bearer token for the admin REST API. If unset, `hordewatch serve` "
        "generates one into <data_dir>/admin-token (mode 0600).",
    )
    viewer_token: SecretStr | None = Field(
        None, description="Optional read-only bearer token: may read, never change."
    )

    # --- cadences ----------------------------------------------------------------------
    checkpoint_every_steps: int = Field(1000, ge=1)
    checkpoint_every_seconds: float = _finite(300.0, gt=0)
    checkpoints_kept: int = Field(2, ge=1, description="Newest restorable checkpoints kept per device (with "
                                  "every checkpoint their delta chains need).")
    # bench/checkpoints.py: see the README's "Checkpoints" paragraph for the measured trade-off.
    checkpoint_full_every: int = Field(
        10, ge=1, description="Every K-th checkpoint holds the whole state, the others only the feature rows "
        "changed since the previous checkpoint (a restore reads the full one and up to K - 1 deltas); "
        "1: every checkpoint whole.")
    histogram_every_steps: int = Field(100, ge=1, description="Step-size histogram cadence K.")
    # 0.05 log10 per bin: healthy step sizes sit within about one decade around the initial
    # 1/n_active, and a 0.2-wide bin (the first default) put nearly all of them in one bin.
    histogram_bins: int = Field(120, ge=1, le=1000, description="Bins of the step-size histograms, 1 to 1000 "
                                "(each snapshot stores GVFs x (bins + 2) counts: 1000 bins of 108 GVFs are 0.4 MB).")
    histogram_log10_min: float = _finite(-6.0, ge=-324, le=309, description="Lower edge of the first bin (log10 "
                                         "step size). -324 to 309 (a float64's log10).")
    histogram_log10_max: float = _finite(0.0, ge=-324, le=309, description="Upper edge of the last bin (log10 "
                                         "step size). -324 to 309 (a float64's log10).")
    predictions_every_steps: int = Field(1, ge=1, description="Store predictions every N readings.")
    learn_chunk_readings: int = Field(256, ge=1, description="Readings a learner reads from the log at once.")
    learn_interval_seconds: float = _finite(
        0.5, ge=0, le=60, description="Pause of a caught-up learner before it reads the log again (batches "
        "its database writes; predictions lag by up to this much, acks not at all). At most 60: a checkpoint or "
        "baseline request waits for the pause to end (and at most 120 s in all).")
    learner_slots: Annotated[int, Field(ge=0, le=1024)] | Literal["auto"] = Field(
        "auto", description="How many of a process's learners learn a chunk at once (reading it from "
        "the log, with the reads of the learners waiting; learning it, writing what it derived); the others wait their turn. Python runs one thread at a "
        "time: a hundred learner threads all at once made each chunk take 25 to 30 x its CPU time and starved "
        "the database's write lock (bench/fleet.py, 100 devices, one worker, SQLite: p99 ack 531 ms at 0 against "
        "35 ms at 2). 'auto' (the default): 2 for an engine profile of 10,000 prototypes or more, 2 in a "
        "`hordewatch worker` on Postgres, else 1 (learner_slots_for; Postgres, one worker, 400 devices: learner lag 1.2 "
        "to 2.2 s with two against 5.5 to 13.2 s with one, the worker's CPU 82 to 87 % of a core against 68 to 71). "
        "Measured on this machine's two vCPUs: at the default 4,000 two learners at once cost "
        "2.1 x the CPU per reading of one and learn 0.68 x as many readings per second (bench/reading.py); at "
        "the paper's 30,000 the compiled kernels are most of a reading and two run side by side (bench/fleet.py "
        "--paper, one worker, 60 devices: lag 13.8 s with 1, within 5 s with 2). 0: no bound.")
    derived_gather_seconds: float = _finite(
        0.05, ge=0, le=1.0, description="> 0: the learners of one process commit their derived rows "
        "(predictions, snapshots, baselines, alerts) together: the process's derived writer gathers them for up "
        "to this long, then commits them in one transaction, each device's write still checked against its "
        "lease (6 to 8 x less CPU for the derived writes, measured; each chunk then waits up to this long). "
        "bench/fleet.py --binary, SQLite, one worker, 300 devices: learner lag 1.2 s at 0.05 against 6.2 s at 0. "
        "0: each learner commits its own chunk's rows. At most 1 (as log_gather_seconds).")
    # inf allowed (documented: never a gap; tests/test_settings_bounds.py runs a pipeline with it).
    max_gap_seconds: float = Field(
        60.0, gt=0, description="The floor of the gap limit: a reading more than max(this, 10 x the device's "
        "measured sample period) seconds (device time) after the previous learned one starts a new episode: no "
        "transition is learned across the gap (engine.pipeline, invariants 6 and 7); inf: never.")

    # --- retention ---------------------------------------------------------------------
    retention_seconds: float = _finite(
        7 * 24 * 3600.0,
        gt=0, le=3_153_600_000,
        description="Readings and predictions older than this and covered by the oldest kept "
        "checkpoint are pruned. At most 3.1536e9 (100 years: the cutoff is a date).",
    )
    prune_every_seconds: float = _finite(600.0, gt=0)

    # --- fleet: learning in worker processes (issue 13) --------------------------------
    learners: Literal["in-process", "external"] = Field(
        "in-process", description="Who learns: 'in-process', the server's own learner threads (one per device; "
        "run one server per database); 'external', `hordewatch worker` processes holding leases in the "
        "database (the server then only stores and serves: its model, status and baseline-status reads come from "
        "what the workers stored; checkpoint and baseline capture/reset requests go to the worker holding the "
        "device's lease as learner_requests rows).")
    lease_seconds: float = _finite(
        10.0, gt=0, le=MAX_WAIT_SECONDS, description="A worker's lease on a device (and its heartbeat) lasts "
        "this long unless renewed: a worker that died is replaced after at most this plus worker_poll_seconds. "
        "At most 86400 (a day).")
    worker_poll_seconds: float = _finite(
        1.0, gt=0, le=MAX_WAIT_SECONDS, description="How often a worker renews its leases and claims free or "
        "expired ones (keep it well below lease_seconds). At most 86400.")
    local_workers: Annotated[int, Field(ge=0)] | Literal["auto"] = Field(
        0, description="On SQLite, how many `hordewatch worker` processes `hordewatch serve` starts and "
        "supervises (restarted when one dies, stopped with the server); the server then learns nothing itself. "
        "'auto': one per core; 0: none, the server's own learner threads learn. Not used on Postgres, where "
        "workers are started on their own (any number, any host).")
    request_take_seconds: float = _finite(
        30.0, gt=0, le=120, description="With external workers, how long a checkpoint or "
        "baseline request waits for the worker holding the device's lease to take it before it is withdrawn "
        "(503; it never runs later). 30 s covers a dead worker's takeover (lease plus poll) and the new "
        "learner's restore on a loaded machine; at most 120, the wait for a taken request's answer.")
    worker_niceness: Annotated[int, Field(ge=0, le=19)] | Literal["auto"] = Field(
        "auto", description="The CPU niceness a `hordewatch worker` process takes at start (at least this; 0: the "
        "one it was started with). 'auto' (the default): 10 for each of two or more local workers of one `hordewatch "
        "serve` (they share the server's cores: the kernel then runs the server first), else 0 (a worker of its own "
        "cannot know what shares its host: set it where workers run beside a server). bench/fleet.py --binary, "
        "Postgres, 400 devices, interleaved pairs: 2 workers at 10 4 of 4 windows ok (p99 ack 24 to 46 ms) against "
        "1 of 4 at 0 (29 to 1,005 ms); SQLite 2 of 4 (p99 82 to 176) against 1 of 4 (94 to 224); but 1 worker at 10 "
        "lags 16 s against 5 to 7 s at 0 (its one chunk slot loses the cores to the server and Postgres).")
    worker_stop_seconds: float = _finite(
        4.0, gt=0, le=MAX_WAIT_SECONDS, description="On SIGTERM, longest wait for a worker's final checkpoints "
        "before its leases are released anyway. At most 86400.")

    gil_switch_interval_s: float = _finite(
        0.0005, gt=0, le=1.0, description="sys.setswitchinterval of the server (Python's default: 0.005). "
        "At most 1.")
    worker_gil_switch_interval_s: float = _finite(
        0.005, gt=0, le=1.0, description="sys.setswitchinterval of a worker (hordewatch worker, and the local "
        "workers of serve). Every thread waiting for the interpreter wakes once per interval: with a worker's "
        "hundreds of learner threads, the server's 0.0005 starved the thread holding the interpreter (a "
        "collection, a write transaction) for seconds. At most 1.")

    # --- input limits ------------------------------------------------------------------
    # 4 MiB: a JSON batch of max_frames_per_message (1,000) full-precision readings of the MPL's
    # 108 sensors is 2.15 MB (about 20 bytes per value), so the two defaults agree with room to
    # spare; as binary records the same batch is 880 kB. (At 1 MiB only 400 such frames fit.)
    max_message_bytes: int = Field(
        4 << 20, ge=64, description="Largest WebSocket message accepted (4 MiB: 1,000 JSON frames of "
        "108 full-precision values fit, about 20 bytes a value).")
    max_model_bytes: int = Field(
        2 * 1024**3, ge=1, description="Largest learner state a new device may have: the Horde's arrays, "
        "engine.profile.state_bytes(profile, sensors), what each checkpoint holds (a running learner "
        "needs about twice this in memory). A device over it is refused with a 422 naming engine.prototypes.")
    max_frames_per_message: int = Field(1000, ge=1, description="Most frames in one ingest message.")
    max_seq_gap: int = Field(
        1_000_000_000, ge=1, le=2**62, description="Largest step from a device's last stored seq (or, with "
        "nothing stored, from -1) to its next frame's, and between frames of one message; a frame beyond it "
        "is refused (seq_gap_too_large), so that no frame can jump to 2**63 - 1 and block the device.")
    ingest_idle_timeout_seconds: float = _finite(
        300.0, ge=0, description="An ingest socket that sends no message for this long is closed (code 4408, "
        "a reason naming the timeout): half-open and abandoned sockets do not pile up. 0: never.")
    ws_ping_interval_seconds: float = _finite(
        20.0, gt=0, description="The server pings every WebSocket this often (the WebSocket layer's keepalive).")
    ws_ping_timeout_seconds: float = _finite(
        20.0, gt=0, description="A WebSocket whose pong has not come this long after a ping is closed (1011).")
    max_consecutive_errors: int = Field(
        10, ge=1, description="Invalid messages in a row before the socket is closed (1008)."
    )
    log_write_batch: int = Field(
        2000, ge=1, description="Most readings in one group commit of the readings log."
    )
    log_gather_seconds: float = _finite(
        0.005, ge=0, le=1.0,
        description="While messages arrive faster than one per this long (the rate over the last group "
        "commit), the log writer waits up to this long for more before it commits: a commit's CPU is mostly "
        "per commit (SQLite here: 165 us for one row, 20 us a row at ten). A lone device's reading is "
        "committed at once. 0: never wait.")
    # Per-device limits (helper C, hardening). A device over its rate gets an error frame
    # "rate_limited" naming the limit; a device whose readings waiting for the log writer
    # reach max_queued_readings_per_device is not read from until they are stored
    # (back-pressure through TCP), so memory stays bounded whatever the senders do.
    rate_limit_readings_per_second: float = _finite(
        1000.0, ge=0, description="Average readings per second a device may send (token bucket; 0: no limit).")
    rate_limit_burst_readings: int = Field(
        10_000, ge=1, description="Readings a device may send at once above its rate (bucket size).")
    max_queued_readings_per_device: int = Field(
        10_000, ge=1, description="Readings of one device waiting to be stored before its sockets stop being read.")

    # --- operations (helper C) ------------------------------------------------------------
    log_format: Literal["text", "json"] = Field("text", description="Log lines as text or as JSON lines.")
    metrics_public: bool = Field(
        False, description="Serve /metrics without a credential (default: a reader token is needed).")
    shutdown_drain_seconds: float = _finite(
        10.0, ge=0, description="On SIGTERM: longest wait for ingest sockets to finish and acknowledge "
        "the message they are storing before they are closed.")

    # --- detection: the healthy baseline and the step-size divergence detector --------------
    baseline_warmup_steps: int = Field(
        6000, ge=0, description="Learning steps before a new device's healthy baseline starts to "
        "gather (step sizes move fast early in learning; those snapshots are left out).")
    baseline_span_steps: int = Field(
        4000, ge=1, description="Learning steps of snapshots a baseline is fitted from; the baseline "
        "is captured automatically at warm-up + span, and after a reset at reset + span.")
    detection_window_snapshots: int = Field(
        10, ge=1, description="Snapshots over which a GVF's relative step-size level's change is measured.")
    detection_threshold: float = _finite(
        DEFAULT_DETECTION_THRESHOLD, gt=0, description="Threshold on the absolute divergence statistic "
        "(baseline units). Default: calibrated by bench/detection.py for 1 false alarm per 8 h "
        "of healthy streaming.")
    detection_attribution_ratio: float = _finite(
        0.5, gt=0, le=1, description="A sensor is implicated if beyond the threshold and at least this "
        "fraction of the strongest statistic of the same sign.")
    detection_critical_factor: float = _finite(
        2.0, ge=1, description="An alert is critical when its statistic is this many thresholds.")
    detection_tail_level: float = _finite(
        DEFAULT_TAIL["level"], description="Calibrated tail (bench/detection.py): level of the fitted excursions.")
    detection_tail_scale: float = _finite(
        DEFAULT_TAIL["scale"], gt=0, description="Calibrated tail: exponential scale of excursion peaks.")
    detection_tail_excursions_per_hour: float = _finite(
        DEFAULT_TAIL["excursions_per_hour"], ge=0, description="Calibrated tail: healthy excursions above "
        "the level per hour.")
    detection_tail_snapshots_per_hour: float = _finite(
        DEFAULT_TAIL["snapshots_per_hour"], gt=0, description="Calibrated tail: snapshots per hour of "
        "the calibration streams (to turn excursions per hour into a p-value per evaluation).")

    # --- detection: TD-error residuals (engine.residuals.TDResidualMonitor) -------------------
    # Calibrated per device from the same healthy sample as the step-size baseline (fitted with it,
    # captured and reset with it) and the residual_calibration_seconds after it: alert kinds biased,
    # noisy, flat. On by default: they are what the detection benchmark measures as the product's
    # detector (method hordewatch), and what catches added noise on the real UR3 arm.
    residual_enabled: bool = Field(
        True, description="Judge each GVF's windowed TD errors (prediction-error residuals) against the device's "
        "own healthy data: alerts of kind biased (mean moved), noisy (spread up), flat (spread down). A device "
        "of fewer than three sensors has none (each residual is judged against the median sensor's).")
    residual_window_seconds: float = _finite(
        DETECTOR_DEFAULTS["residual_window_seconds"], gt=0,
        description="The residual window, in seconds of device time.")
    residual_min_coverage: float = _finite(
        DETECTOR_DEFAULTS["residual_min_coverage"], gt=0, le=1, description="Fraction of the window it must span "
        "(without a gap) to be judged.")
    residual_min_samples: int = Field(
        DETECTOR_DEFAULTS["residual_min_samples"], ge=2, description="TD-error vectors the window must hold to be "
        "judged.")
    residual_spread_floor: float = _finite(
        DETECTOR_DEFAULTS["residual_spread_floor"], gt=0, description="Added to each TD-error "
        "standard deviation before its log (normalised TD errors are of order 0.01-0.1; a flat sensor's are 0).")
    residual_min_relative_scale: float = _finite(
        DETECTOR_DEFAULTS["residual_min_relative_scale"], ge=0, le=1, description="Each sensor's healthy scale of "
        "the windowed mean residual is at least this fraction of the median sensor's (a sensor quiet in the "
        "healthy sample is not infinitely sensitive).")
    residual_spread_min_relative_scale: float = _finite(
        DETECTOR_DEFAULTS["residual_spread_min_relative_scale"], ge=0, le=1, description="The same floor for the "
        "scale of the residuals' log spread (chosen on the UR3's calibration session: the sensors whose spread "
        "scale came out below the median's were its largest healthy excursions).")
    residual_flat_spread_ratio: float = _finite(
        DETECTOR_DEFAULTS["residual_flat_spread_ratio"], gt=0, le=1, description="A falling residual spread "
        "raises a flat alert only once the sensor's spread is at most this fraction of its healthy level (1: any "
        "fall beyond the threshold; healthy UR3 sensors drift down to 0.64x).")
    residual_attribution_ratio: float = _finite(
        DETECTOR_DEFAULTS["residual_attribution_ratio"], gt=0, le=1, description="A sensor is implicated when its "
        "residual statistic is beyond the threshold and at least this fraction of the strongest's.")
    residual_threshold_margin: float = _finite(
        DETECTOR_DEFAULTS["residual_threshold_margin"], gt=0, description="Each residual "
        "threshold is this many times the largest |z| of the device's own healthy sample (or the floor).")
    residual_threshold_floor: float = _finite(
        DETECTOR_DEFAULTS["residual_threshold_floor"], gt=0, description="The residual "
        "thresholds' floor, in healthy standard deviations (a short or quiet healthy sample).")
    residual_settle_seconds: float = _finite(
        DETECTOR_DEFAULTS["residual_settle_seconds"], ge=0, description="Seconds of device "
        "time after a time gap (a new episode) during which the residuals are not judged (the Horde catches up "
        "with what changed while the device was away, e.g. joints that warmed up).")
    residual_calibration_seconds: float = _finite(
        DETECTOR_DEFAULTS["residual_calibration_seconds"], ge=0, description="Seconds of "
        "healthy device time after the baseline's sample (gaps and settling not counted) over which the "
        "residuals keep calibrating, not judged, before their level, scale and thresholds are fitted on the "
        "sample and this extension together; 0: from the sample alone.")

    # --- detection: reading checks (engine.reading_checks.ReadingChecks) ---------------------
    reading_checks_enabled: bool = Field(
        True, description="Check the raw readings: stuck (exactly constant for too long), missing (a sensor not "
        "reporting for too long), out_of_range (outside the registered range; needs no calibration).")
    reading_checks_stuck_floor_seconds: float = _finite(
        DETECTOR_DEFAULTS["reading_checks_stuck_floor_seconds"], gt=0,
        description="A reading is stuck once constant for max(this, stuck factor x its longest constant run in "
        "the healthy sample) seconds of device time.")
    reading_checks_stuck_factor: float = _finite(
        DETECTOR_DEFAULTS["reading_checks_stuck_factor"], gt=0,
        description="The stuck limit's factor on the sensor's longest healthy constant run.")
    reading_checks_missing_floor_seconds: float = _finite(
        DETECTOR_DEFAULTS["reading_checks_missing_floor_seconds"], gt=0,
        description="A sensor is missing once it has not reported for max(this, missing factor x its longest "
        "healthy missing stretch) seconds of device time.")
    reading_checks_missing_factor: float = _finite(
        DETECTOR_DEFAULTS["reading_checks_missing_factor"], gt=0,
        description="The missing limit's factor on the sensor's longest healthy missing stretch.")

    # --- alerts ------------------------------------------------------------------------
    alert_pending_seconds: float = _finite(
        60.0, ge=0, description="Device time a detector condition must hold before its alert fires.")
    alert_resolve_seconds: float = _finite(
        120.0, ge=0, description="Device time a condition must be absent before its alert resolves.")
    no_data_seconds: float = _finite(
        60.0, gt=0, description="A device that has streamed and then sent nothing for this long (wall "
        "clock) gets a no_data alert; it resolves when readings arrive again.")
    no_data_check_seconds: float = _finite(
        5.0, gt=0, le=MAX_WAIT_SECONDS, description="How often the no-data watcher looks at every device's last "
        "reading. At most 86400.")
    webhook_urls: list[str] = Field(
        default_factory=list, description='Alertmanager-style webhook receivers, as a JSON list '
        '(HORDEWATCH_WEBHOOK_URLS=\'["https://example.org/hook"]\'): posted to when an alert fires '
        'and when it resolves.')
    webhook_max_attempts: int = Field(5, ge=1, le=100, description="Deliveries tried per notification and "
                                      "receiver, 1 to 100 (with no backoff, a million were accepted: a dead receiver "
                                      "was asked a million times in a row, a delivery thread held all the while).")
    webhook_backoff_seconds: float = _finite(
        1.0, ge=0, le=MAX_WAIT_SECONDS, description="Wait before the second attempt; it doubles before each "
        "further one. The longest, this x 2**(webhook_max_attempts - 2), is at most 86400.")
    webhook_timeout_seconds: float = _finite(5.0, gt=0, le=MAX_WAIT_SECONDS,
                                             description="Timeout of one webhook request. At most 86400.")
    webhook_repeat_seconds: float = _finite(
        4 * 3600.0, gt=0, description="A firing alert is notified again this long after its last "
        "notification while it fires (Alertmanager's repeat_interval), and once soon after the server "
        "starts (a notification may have been lost with the previous process).")
    external_url: str | None = Field(
        None, description="The URL people reach this server at (e.g. https://hordewatch.example.org); webhooks "
        "send it as externalURL and build each alert's absolute generatorURL on it. Default: "
        "http://<host>:<port>.")
    webhook_queue_size: int = Field(
        1000, ge=1, description="Notifications queued per receiver; beyond it new ones are dropped (and "
        "counted and logged), so that a dead receiver never holds up the detector.")

    @field_validator("admin_token", "viewer_token", mode="before")
    @classmethod
    def _empty_token_is_unset(cls, token):
        # docker-compose passes an unset variable as "": that must mean no token, never "".
        if token is None or (isinstance(token, str) and not token.strip()):
            return None
        return token

    @field_validator("webhook_urls")
    @classmethod
    def _check_webhook_urls(cls, urls: list[str]) -> list[str]:
        for url in urls:
            scheme, _, rest = url.partition("://")
            if scheme not in ("http", "https") or not rest.strip("/"):
                raise ValueError(f"webhook URL {url!r} is not an http:// or https:// URL")
        return urls

    @field_validator("database_url")
    @classmethod
    def _check_database_url(cls, url: str | None) -> str | None:
        # Refused here, not when the engine is made: an in-memory SQLite failed make_engine with a
        # TypeError (and no worker process could share it), an uninstalled driver with a traceback.
        if url is None or not url.strip():
            return None
        return database_url_problem_or_url(url)

    @field_validator("external_url")
    @classmethod
    def _check_external_url(cls, url: str | None) -> str | None:
        if url is None or not url.strip():
            return None
        scheme, _, rest = url.partition("://")
        if scheme not in ("http", "https") or not rest.strip("/"):
            raise ValueError(f"external URL {url!r} is not an http:// or https:// URL")
        return url.rstrip("/")

    @property
    def resolved_external_url(self) -> str:
        """external_url, else http://<host>:<port> (what a browser on this machine reaches)."""
        if self.external_url:
            return self.external_url
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    # --- dashboard ---------------------------------------------------------------------
    dashboard_push_interval_seconds: float = _finite(
        1.0, gt=0, description="How often the dashboard's WebSocket (/ws/dashboard) pushes changes.")
    dashboard_silent_after_seconds: float = _finite(
        10.0, gt=0, description="A device that sent nothing for this long shows as silent on the dashboard.")
    dashboard_auth_timeout_seconds: float = _finite(
        10.0, gt=0, description="Time a dashboard WebSocket has to send its token before it is closed.")
    static_dir: Path | None = Field(
        None, description="Folder of the dashboard's pages; default: the repository's static/ beside "
        "the app package, else ./static.")

    @field_validator(*ENGINE_SETTINGS, mode="wrap")
    @classmethod
    def _name_the_variable(cls, value: Any, handler: ValidatorFunctionWrapHandler, info) -> Any:
        # A bad engine setting is usually an environment variable: say which one.
        try:
            return handler(value)
        except ValidationError as error:
            variable = ENV_PREFIX + info.field_name.upper()
            raise PydanticCustomError("engine_setting", "{variable}: {problem} (got {value})", {
                "variable": variable, "problem": error.errors()[0]["msg"], "value": repr(value)}) from None

    @model_validator(mode="after")
    def _check_ranges(self) -> "Settings":
        if self.worker_poll_seconds >= self.lease_seconds:
            raise ValueError("worker_poll_seconds must be below lease_seconds (a worker renews at each poll)")
        if self.histogram_log10_min >= self.histogram_log10_max:
            raise ValueError("histogram_log10_min must be below histogram_log10_max")
        if (self.histogram_log10_max - self.histogram_log10_min) / self.histogram_bins < MIN_BIN_LOG10:
            # Narrower bins make the binning's scale (bins / width) overflow: the learner's histogram fails.
            raise ValueError(f"the step-size histogram's bins must be at least {MIN_BIN_LOG10:g} (log10) wide: "
                             "(histogram_log10_max - histogram_log10_min) / histogram_bins is "
                             f"{(self.histogram_log10_max - self.histogram_log10_min) / self.histogram_bins:g}")
        doublings = self.webhook_max_attempts - 2  # the wait before the last attempt: backoff x 2**doublings
        if self.webhook_backoff_seconds > 0 and doublings > 0 and (
                doublings > 64 or self.webhook_backoff_seconds * 2.0 ** doublings > MAX_WAIT_SECONDS):
            raise ValueError(f"webhook_backoff_seconds x 2**(webhook_max_attempts - 2), the wait before the last "
                             f"attempt, must be at most {MAX_WAIT_SECONDS:g} s (got {self.webhook_backoff_seconds:g} "
                             f"x 2**{doublings})")
        try:
            self.engine_profile()  # the rules between settings (alpha against n_active)
        except ProfileError as error:
            raise ValueError(f"{engine_env_name(error.field)}: {error.reason}") from None
        return self

    def engine_profile(self) -> "EngineProfile":
        """The engine profile new devices get (``HORDEWATCH_ENGINE_*``)."""
        return EngineProfile(**{spec.name: getattr(self, engine_setting_name(spec.name))
                                for spec in PROFILE_FIELDS})

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'hordewatch.db').resolve()}"

    @property
    def admin_token_file(self) -> Path:
        return self.data_dir / "admin-token"

    @property
    def ws_protocol_max_bytes(self) -> int:
        # The protocol-level limit is above the application's, so that a message a little
        # too large gets an error frame naming the problem; only a far larger one is cut by
        # the WebSocket layer itself (close 1009).
        return 4 * self.max_message_bytes


#: The one Postgres driver the service installs (a URL without a driver is given it).
POSTGRES_DRIVER = "postgresql+psycopg"


def database_url_problem_or_url(url: str) -> str:
    """``url`` as the service uses it (``postgresql://`` or ``postgres://`` get :data:`POSTGRES_DRIVER`),
    or a :class:`PydanticCustomError` naming HORDEWATCH_DATABASE_URL and what is wrong (the password hidden)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    variable = ENV_PREFIX + "DATABASE_URL"
    expected = f"sqlite:///path/to/file.db or {POSTGRES_DRIVER}://user@host:5432/db"
    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError):
        raise PydanticCustomError("database_url", "{variable}: not a database URL (expected {expected})",
                                  {"variable": variable, "expected": expected}) from None
    shown = repr(url if parsed.password is None else parsed.render_as_string(hide_password=True))

    def refuse(problem: str):
        raise PydanticCustomError("database_url", "{variable}: {problem} (got {shown})",
                                  {"variable": variable, "problem": problem, "shown": shown})

    backend, driver = parsed.get_backend_name(), parsed.drivername.partition("+")[2]
    if backend == "sqlite":
        if not parsed.database or parsed.database == ":memory:" or parsed.query.get("mode") == "memory":
            refuse("an in-memory SQLite database cannot be shared by the server and its workers, nor survive a "
                   "restart; give a file: sqlite:///path/to/file.db")
        return url
    if backend in ("postgresql", "postgres"):
        if parsed.drivername == POSTGRES_DRIVER:
            return url
        if not driver:
            return parsed.set(drivername=POSTGRES_DRIVER).render_as_string(hide_password=False)
        refuse(f"the Postgres driver {driver!r} is not installed; use {POSTGRES_DRIVER}://")
    refuse(f"hordewatch runs on SQLite or Postgres, not {backend!r} (expected {expected})")


def describe_settings_error(error: ValidationError) -> str:
    """One line per refused setting, naming its environment variable (for a start-up message:
    ``hordewatch serve`` should print this and exit, not a traceback)."""
    lines = []
    for problem in error.errors(include_url=False):
        message = problem["msg"].removeprefix("Value error, ")
        variable = ENV_PREFIX + str(problem["loc"][0]).upper() if problem["loc"] else ""
        if variable and not message.startswith(variable):
            message = f"{variable}: {message} (got {problem['input']!r})"
        lines.append(message)
    return "\n".join(lines)


@lru_cache
def get_settings() -> Settings:
    return Settings()
