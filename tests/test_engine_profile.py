"""One engine profile definition (engine.profile.PROFILE_FIELDS) and its bounds, as a property.

Profiles are drawn at and beyond every bound (the bound itself, one ulp either side,
non-finite, huge, negative, wrong types), alone and several at once. For each drawn profile,
each of the three ways in (the engine's EngineProfile, the REST overrides of POST
/api/devices merged as the service merges them, the HORDEWATCH_ENGINE_* settings) either
refuses it, naming the setting, or gives a profile whose learner learns 1,000 readings through
the service's own path (HordePipeline under the service's baseline policy, HordeMonitor) with
finite predictions, positive finite step sizes and finite snapshot summaries. Where the value
has the setting's own type, the three must agree.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings as hypothesis_settings, strategies as st
from pydantic import ValidationError

from app.config import ENV_PREFIX, Settings, describe_settings_error, engine_env_name, engine_setting_name
from app.devices.schemas import DeviceRead, EngineProfileOverrides, EngineProfileSchema
from app.devices.service import device_profile
from app.monitoring.detection import policy_from_settings
from conftest import SMALL_ENGINE
from engine.detection import log_step_size_means
from engine.monitoring import HordeMonitor
from engine.mpl import MPL_SENSORS, MPLSession
from engine.pipeline import HordePipeline
from engine.profile import FIELDS_BY_NAME, MAX_SEED, PROFILE_FIELDS, EngineProfile, ProfileError, state_bytes

REPO = Path(__file__).resolve().parent.parent
THETA_MAX = FIELDS_BY_NAME["theta"].le
NAMES = [spec.name for spec in PROFILE_FIELDS]
#: The drawn profiles start from the test servers' engine (500 prototypes) so that they learn quickly.
BASE = EngineProfile(prototypes=int(SMALL_ENGINE["HORDEWATCH_ENGINE_PROTOTYPES"]),
                     active_ratio=float(SMALL_ENGINE["HORDEWATCH_ENGINE_ACTIVE_RATIO"]))
#: Accepted profiles above this many prototypes are checked for acceptance only, not learned.
LEARN_AT_MOST_PROTOTYPES = 2000
N_READINGS = 1000
SENSORS = [MPL_SENSORS[i] for i in (0, 13, 40, 75)]  # a position, a velocity, a load, a pressure
LOW, HIGH = [s.low for s in SENSORS], [s.high for s in SENSORS]
MAX_MODEL_BYTES = Settings(_env_file=None).max_model_bytes


def _streams():
    mpl = MPLSession(duration_s=N_READINGS * 0.3, seed=11).generate()
    columns = [i for i, name in enumerate(mpl.sensor_names) if name in {s.name for s in SENSORS}]
    smooth = mpl.values[:N_READINGS, columns]
    noise = np.random.default_rng(5).uniform(LOW, HIGH, size=(N_READINGS, len(SENSORS)))
    times = np.arange(N_READINGS) * 0.265
    return {"mpl": (times, smooth), "noise": (times, noise)}


STREAMS = _streams()
# The service's detector, with a warm-up and span short enough that a baseline is fitted and
# scored within the 1,000 readings (the detector refuses non-finite summaries).
POLICY_SETTINGS = Settings(_env_file=None, baseline_warmup_steps=200, baseline_span_steps=300,
                           detection_window_snapshots=3)


def learn(profile: EngineProfile, stream: str = "noise") -> None:
    """1,000 readings through the service's path; every prediction, step size and summary finite."""
    names = [s.name for s in SENSORS]
    pipeline = HordePipeline(LOW, HIGH, profile, names, snapshot_every=50)
    monitor = HordeMonitor(pipeline, policy_from_settings(names, POLICY_SETTINGS))
    times, values = STREAMS[stream]
    # Cumulants (normalised readings) lie in [0, 1), so no return exceeds 1 / (1 - gamma); a
    # prediction far beyond it is a learner that diverges, finite or not yet.
    largest = 10.0 / (1.0 - profile.gamma) if profile.gamma < 1 else math.inf
    snapshots = 0
    for start in range(0, N_READINGS, 250):
        for reading in monitor.learn_batch(times[start:start + 250], values[start:start + 250]):
            learned = reading.learned
            assert np.all(np.isfinite(learned.predictions)), (profile, learned.t, learned.predictions)
            assert np.abs(learned.predictions).max() <= largest, (profile, learned.t, learned.predictions)
            if learned.snapshot is not None:
                snapshots += 1
                step_sizes = learned.snapshot.updated_step_sizes
                assert np.all(np.isfinite(step_sizes)) and np.all(step_sizes > 0), (profile, step_sizes.min())
                summary = log_step_size_means(step_sizes)
                assert np.all(np.isfinite(summary)), (profile, summary)
                assert reading.observation is not None and np.all(np.isfinite(reading.observation.log_means))
    assert pipeline.steps == N_READINGS - 1 and snapshots == (N_READINGS - 1) // 50
    assert monitor.policy.detector.baseline is not None  # fitted, and scored after


# ------------------------------------------------------------------ the values drawn
def _edges(spec) -> list:
    """The setting's bounds, one step inside and outside each, and its default."""
    values = [spec.default]
    for key, bound in spec.bounds().items():
        if spec.type is int:
            values += [int(bound), int(bound) - 1, int(bound) + 1]
        else:
            values += [float(bound), math.nextafter(bound, math.inf), math.nextafter(bound, -math.inf)]
    return values


def _beyond(spec) -> list:
    """Values no bound should let through (or that only wrong types would)."""
    if spec.choices is not None:
        return ["", spec.choices[0].upper(), "float16", "sgd", 1, None]
    common = [None, "abc", [1], {}, True, "1"]
    if spec.type is int:
        return common + [-1, 0, 2**63, 2**64, -(2**63) - 1, 10**30, 1.5, 5.0]
    return common + [math.inf, -math.inf, math.nan, 1e308, -1e308, -1.0, 0.0, -0.0, 5e-324, 1e-300]


def _inside(spec) -> st.SearchStrategy:
    if spec.choices is not None:
        return st.sampled_from(spec.choices)
    low = spec.ge if spec.ge is not None else spec.gt
    high = spec.le if spec.le is not None else spec.lt
    if spec.type is int:
        return st.integers(int(low if spec.ge is not None else low + 1), int(high if spec.le is not None else high - 1))
    return st.floats(low, high, exclude_min=spec.gt is not None, exclude_max=spec.lt is not None)


def value_strategy(name: str) -> st.SearchStrategy:
    spec = FIELDS_BY_NAME[name]
    return st.one_of(st.sampled_from(_edges(spec)), st.sampled_from(_beyond(spec)), _inside(spec))


#: One to four settings changed at once (several extremes together, not only one at a time).
drawn_overrides = st.lists(st.sampled_from(NAMES), min_size=1, max_size=4).flatmap(
    lambda names: st.fixed_dictionaries({name: value_strategy(name) for name in sorted(set(names))}))


def _own_type(name: str, value) -> bool:
    spec = FIELDS_BY_NAME[name]
    if spec.choices is not None:
        return isinstance(value, str)
    if isinstance(value, bool) or value is None:
        return value is None and spec.optional
    return isinstance(value, int) if spec.type is int else isinstance(value, (int, float))


# ------------------------------------------------------------------ the three ways in
def via_engine(overrides: dict) -> EngineProfile | ProfileError:
    try:
        return EngineProfile(**{**BASE.to_dict(), **overrides})
    except ProfileError as error:
        return error


def via_rest(overrides: dict, n_sensors: int = len(SENSORS)) -> EngineProfile | tuple[str, ...]:
    """The profile POST /api/devices would store, or the loc of its refusal (after "engine")."""
    try:
        parsed = EngineProfileOverrides.model_validate(overrides)
    except ValidationError as error:
        return tuple(error.errors()[0]["loc"])
    try:
        return device_profile(BASE, parsed.model_dump(exclude_none=True), n_sensors, MAX_MODEL_BYTES)
    except ProfileError as error:
        return (error.field,)


def via_settings(overrides: dict) -> EngineProfile | ValidationError:
    values = {engine_setting_name(name): value for name, value in {**BASE.to_dict(), **overrides}.items()}
    try:
        return Settings(_env_file=None, **values).engine_profile()
    except ValidationError as error:
        return error


def check_one_way(outcome, overrides: dict) -> EngineProfile | None:
    """Refused naming a drawn setting (or alpha, whose bound depends on the others), or learns."""
    if isinstance(outcome, EngineProfile):
        if outcome.prototypes <= LEARN_AT_MOST_PROTOTYPES:
            learn(outcome)
            event("accepted and learned")
        else:
            event("accepted, too large to learn here")
        return outcome
    event("refused")
    allowed = set(overrides) | {"alpha"}
    if isinstance(outcome, ProfileError):
        assert outcome.field in allowed, (outcome, overrides)
    elif isinstance(outcome, tuple):
        assert outcome[0] in allowed, (outcome, overrides)
    else:  # a Settings ValidationError: names the variable
        named = {name for name in allowed if engine_env_name(name) in str(outcome)}
        assert named, (str(outcome), overrides)
    return None


@hypothesis_settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(overrides=drawn_overrides)
def test_a_profile_is_refused_naming_the_setting_or_learns(overrides):
    engine = via_engine(overrides)
    accepted_engine = check_one_way(engine, overrides)
    rest = via_rest(overrides)
    accepted_rest = accepted_engine if rest == accepted_engine else check_one_way(rest, overrides)
    configured = via_settings(overrides)
    accepted_settings = (accepted_engine if configured == accepted_engine
                         else accepted_rest if configured == accepted_rest else check_one_way(configured, overrides))
    if all(_own_type(name, value) for name, value in overrides.items()):
        # One definition: the three agree wherever the value has the setting's own type.
        assert accepted_rest == accepted_engine == accepted_settings, (overrides, engine, rest, configured)


# ------------------------------------------------------------------ each bound, explicitly
@pytest.mark.parametrize("name", NAMES)
def test_every_edge_inside_the_bounds_learns_and_every_one_beyond_is_refused(name):
    spec = FIELDS_BY_NAME[name]
    for value in _edges(spec):
        outcome = via_engine({name: value})
        inside = spec.check(value) is None
        if not inside:
            assert isinstance(outcome, ProfileError) and outcome.field == name, (name, value, outcome)
            assert via_rest({name: value})[0] == name
            assert engine_env_name(name) in str(via_settings({name: value}))
            continue
        if isinstance(outcome, ProfileError):  # only alpha's rule against n_active may refuse inside
            assert outcome.field == "alpha", (name, value, outcome)
            continue
        assert via_rest({name: value}) == outcome == via_settings({name: value})
        if outcome.prototypes <= LEARN_AT_MOST_PROTOTYPES:
            for stream in STREAMS:
                learn(outcome, stream)


def test_the_largest_profile_is_accepted_without_learning_it():
    largest = {"prototypes": 200_000, "active_ratio": 1.0, "seed": MAX_SEED, "tau": 1e9}
    profile = via_engine(largest)
    assert isinstance(profile, EngineProfile) and profile.n_active == 200_000
    assert via_rest(largest) == profile == via_settings(largest)
    assert via_rest({"prototypes": 200_001})[0] == "prototypes"


@pytest.mark.parametrize("extremes", [
    # The corners where TIDBD's step sizes shrink fastest, and TD with traces near gamma * lam = 1.
    {"theta": THETA_MAX, "tau": 1.0, "gamma": math.nextafter(1.0, 0.0), "lam": 1.0, "dtype": "float32"},
    {"theta": THETA_MAX, "tau": 1.0, "gamma": 0.999999, "lam": 1.0, "active_ratio": 1.0, "prototypes": 100},
    {"theta": THETA_MAX, "tau": 1e9, "alpha": 1e-9, "dtype": "float32"},
    {"learner": "td", "gamma": 0.999999, "lam": 1.0},
    {"learner": "td", "gamma": 0.99, "lam": 0.9, "dtype": "float32"},
    {"learner": "td", "alpha": 1 / 16},
    {"learner": "td", "alpha": 1e-9, "dtype": "float32"},
    {"prototypes": 1, "active_ratio": 1.0},
    {"prototypes": 1, "learner": "td", "gamma": 0.0},
    {"prototypes": 2000, "active_ratio": 1.0, "theta": THETA_MAX, "tau": 1.0, "lam": 1.0, "gamma": 0.99},
], ids=lambda extremes: ",".join(f"{k}={v}" for k, v in extremes.items()))
def test_joint_extremes_inside_the_bounds_learn(extremes):
    profile = via_engine(extremes)
    assert isinstance(profile, EngineProfile), profile
    assert via_rest(extremes) == profile == via_settings(extremes)
    for stream in STREAMS:
        learn(profile, stream)


def _forced(**values) -> EngineProfile:
    """A profile beyond the bounds, past the validation (what the engine would do with it)."""
    profile = EngineProfile(prototypes=500)
    for name, value in values.items():
        object.__setattr__(profile, name, value)
    return profile


@pytest.mark.parametrize("beyond", [
    # theta = 1 (the old bound): float32 step sizes underflow to 0 within 1,000 readings.
    {"theta": 1.0, "tau": 1.0, "gamma": 0.999999, "lam": 1.0, "active_ratio": 1.0, "prototypes": 100, "dtype": "float32"},
    # TD at the old bound 1 / n_active with traces near gamma * lam = 1: overflows.
    {"learner": "td", "gamma": 0.999999, "lam": 1.0, "alpha": 1 / 16},
    {"learner": "td", "alpha": 2 / 16},                           # diverges at twice the bound
    {"learner": "td", "alpha": 1e-300, "dtype": "float32"},       # every step size rounds to 0
    {"theta": math.inf},
    {"seed": -1},
], ids=lambda beyond: ",".join(f"{k}={v}" for k, v in beyond.items()))
def test_just_beyond_the_bounds_the_learner_dies(beyond):
    """The bounds are where learners stop running: these, past validation, do not learn 1,000 readings."""
    assert isinstance(via_engine(beyond), ProfileError)
    with pytest.raises((AssertionError, ValueError)):
        learn(_forced(**beyond), "noise")


@pytest.mark.parametrize("overrides, field", [
    ({"seed": -1}, "seed"),
    ({"theta": math.inf}, "theta"),
    ({"theta": math.nan}, "theta"),
    ({"theta": 1.0}, "theta"),                        # kills float32 TIDBD within 300 readings
    ({"alpha": 1e308}, "alpha"),
    ({"alpha": 1 / 8}, "alpha"),                      # above 1 / n_active = 1 / 16
    ({"alpha": 1e-300}, "alpha"),                     # rounds to 0 in float32
    ({"learner": "td", "lam": 0.5, "alpha": 1 / 16}, "alpha"),  # above (1 - gamma * lam) / n_active
    ({"learner": "td", "lam": 1.0, "gamma": 1 - 1e-12}, "alpha"),  # no step size is left
    ({"gamma": 1.0}, "gamma"),
    ({"prototypes": 300_000}, "prototypes"),
    ({"tau": 0.5}, "tau"),
    ({"active_ratio": 0.0}, "active_ratio"),
    ({"dtype": "float16"}, "dtype"),
])
def test_the_reported_bad_profiles_are_refused_naming_the_field(overrides, field):
    engine = via_engine(overrides)
    assert isinstance(engine, ProfileError) and engine.field == field
    assert via_rest(overrides)[0] == field
    error = via_settings(overrides)
    assert isinstance(error, ValidationError) and engine_env_name(field) in str(error)


def test_a_device_whose_learner_state_is_over_the_limit_is_refused_naming_prototypes():
    big = {"prototypes": 200_000}
    assert isinstance(via_rest(big, n_sensors=108), EngineProfile)  # the MPL: 0.7 GB
    assert state_bytes(via_engine(big), 4096) > MAX_MODEL_BYTES
    assert via_rest(big, n_sensors=4096) == ("prototypes",)
    with pytest.raises(ProfileError, match="HORDEWATCH_MAX_MODEL_BYTES") as refused:
        device_profile(BASE, {}, 108, max_model_bytes=state_bytes(BASE, 108) - 1)
    assert refused.value.field == "prototypes"


# ------------------------------------------------------------------ one definition
def test_settings_and_rest_models_are_derived_from_the_profile_fields():
    defaults = Settings(_env_file=None)
    assert defaults.engine_profile() == EngineProfile()  # the same defaults
    overrides = EngineProfileOverrides.model_json_schema()["properties"]
    read = DeviceRead.model_json_schema()["$defs"]["EngineProfile"]["properties"]
    configured = Settings.model_json_schema()["properties"]
    for spec in PROFILE_FIELDS:
        setting = configured[engine_setting_name(spec.name)]
        assert spec.description in setting["description"] and spec.description in overrides[spec.name]["description"]
        assert engine_env_name(spec.name) in overrides[spec.name]["description"]
        assert spec.description == read[spec.name]["description"]
        bounds = {"ge": "minimum", "gt": "exclusiveMinimum", "le": "maximum", "lt": "exclusiveMaximum"}
        for key, value in spec.bounds().items():
            schemas = [setting, *overrides[spec.name].get("anyOf", [overrides[spec.name]])]
            assert any(schema.get(bounds[key]) == value for schema in schemas), (spec.name, key)
    assert set(overrides) == set(read) == set(NAMES) == set(EngineProfileSchema.model_fields)
    assert engine_env_name("lam") == "HORDEWATCH_ENGINE_LAMBDA"


def test_the_test_servers_engine_is_within_the_bounds():
    # As the server reads them: strings, one per HORDEWATCH_ variable.
    configured = Settings(_env_file=None, **{key[len(ENV_PREFIX):].lower(): value for key, value in SMALL_ENGINE.items()})
    profile = configured.engine_profile()
    assert profile == BASE
    learn(profile, "mpl")


# ------------------------------------------------------------------ at start-up
def test_a_settings_error_is_described_by_its_variables():
    with pytest.raises(ValidationError) as refused:
        Settings(_env_file=None, engine_prototypes="300000", port="x")
    assert describe_settings_error(refused.value).splitlines() == [
        "HORDEWATCH_ENGINE_PROTOTYPES: Input should be less than or equal to 200000 (got '300000')",
        "HORDEWATCH_PORT: Input should be a valid integer, unable to parse string as an integer (got 'x')"]
    with pytest.raises(ValidationError) as refused:
        Settings(_env_file=None, engine_alpha=0.5)
    assert describe_settings_error(refused.value).startswith("HORDEWATCH_ENGINE_ALPHA: must be at most 1 / n_active")


@pytest.mark.parametrize("variable, value", [
    ("HORDEWATCH_ENGINE_PROTOTYPES", "300000"),
    ("HORDEWATCH_ENGINE_ALPHA", "0.5"),       # above 1 / n_active: a rule between settings
    ("HORDEWATCH_ENGINE_THETA", "nan"),
])
def test_serve_refuses_to_start_with_an_engine_setting_out_of_bounds(tmp_path, variable, value):
    env = {key: value for key, value in os.environ.items() if not key.startswith(ENV_PREFIX)}
    env.update({variable: value, "HORDEWATCH_DATA_DIR": str(tmp_path),
                "HORDEWATCH_DATABASE_URL": f"sqlite:///{tmp_path / 'hordewatch.db'}",
                "HORDEWATCH_ADMIN_TOKEN": "unused"})
    finished = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", "0"], cwd=tmp_path, env={
        **env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=120)
    assert finished.returncode != 0
    assert variable in finished.stderr, finished.stderr[-3000:]
    assert "Traceback" not in finished.stderr and "invalid settings" in finished.stderr, finished.stderr[-3000:]
    assert not (tmp_path / "hordewatch.db").exists()  # refused before anything was touched
