"""A seeded, deterministic simulator of the paper's Modular Prosthetic Limb (MPL) session.

The paper's MPL recordings are not public; :class:`MPLSession` generates a stream with
the same layout, schedule and kinds of couplings, so that the paper's experiments (and
the service's demo, tests and detection benchmark) can run on it.

One file of about 530 lines, against the project's 400: the sensor layout, the movement
pattern and the physics below are one model of one robot. The couplings index the layout
(joint *j* owns sensors ``4j .. 4j+3``) and the layout's declared ranges bound what the
physics produces (tests/test_mpl.py checks every reading against them), so each part is
read against the others; about a fifth of the file is documentation.

Sensors (108, in this order)
----------------------------
* 0-67: for each of the 17 actuated joints, in the order of :data:`JOINTS`, four
  sensors ``<joint>_position`` (rad), ``<joint>_velocity`` (rad/s), ``<joint>_load``
  (N·m) and ``<joint>_temperature`` (°C). Joint *j* owns indices ``4j .. 4j+3``.
  The joints: shoulder_flexion, shoulder_abduction, humeral_rotation, elbow,
  wrist_rotation, wrist_deviation, wrist_flexion, index_abduction, index_mcp,
  middle_mcp, ring_mcp, little_abduction, little_mcp, thumb_cmc_abduction,
  thumb_cmc_flexion, thumb_mcp, thumb_dip. The elbow is joint 3: indices 12-15.
* 68-82: a 3-axis accelerometer in each fingertip, ``<finger>_accel_x|y|z`` (m/s²), for
  the fingers thumb, index, middle, ring, little.
* 83-107: five pressure pads per fingertip, ``<finger>_pressure_1 .. _5`` (kPa), same
  finger order.

(The real MPL reports 14 pressure pads per fingertip and motor current; we keep the
paper's total of 108 with 5 pads per finger and no current.)

Schedule
--------
Steps are ``step_s = 0.265`` s apart. The session cycles through 5 min of rest (the arm
holds its home pose) and 5 min of movement: a 100 s pattern (reach, pre-grasp, grasp an
object, lift, transport, place, release, withdraw, then flex and extend one finger after
another: thumb, index, middle, ring, little; return home) played three times. The
default 30 min (6,792 steps) is rest 1, movement 1, rest 2, movement 2, rest 3,
movement 3; longer sessions continue the cycle (rest 4, movement 4, ...).

Couplings
---------
* Joint trajectories are minimum-jerk segments between key poses; velocity and
  acceleration are their exact analytic derivatives. Each repeat of the pattern has
  seeded jitter of its key poses (σ 0.04 rad) and key times (± 0.7 s).
* Load = gravity (from the pose of the planar shoulder-elbow-wrist chain, plus the
  object's weight while it is held) + inertia × acceleration + viscous friction ×
  velocity + grip reaction of the fingers in contact.
* Temperature follows a first-order thermal response (time constant 2400 s) to the
  motor effort ``|load| / max load + 6 |velocity| / max velocity`` plus an idle
  heat: it rises over the session, faster while moving.
* Pressure pads read the grip contact while the object is held (fingers flexed past
  their contact angle) and only a noise floor (≥ 0) otherwise.
* Accelerometers read gravity in the fingertip frame (from the chain's pitch and roll)
  plus the tangential and centripetal acceleration of the fingertip.
* Gaussian sensor noise (seeded, σ per sensor in :attr:`MPLSession.noise_std`). At rest
  position, velocity and load are constant up to that noise.
* One load sensor, :data:`DRIFT_SENSOR` (``wrist_flexion_load``), drifts slowly during
  the third rest period (a linear ramp of 8 % of its range) and keeps that offset after.

Examples
--------
>>> stream = MPLSession(duration_s=60.0, seed=1).generate()
>>> stream.values.shape, [p.name for p in stream.periods]
((226, 108), ['rest 1'])
>>> len(MPL_SENSORS), SENSOR_NAMES[SENSOR_GROUPS["elbow"][0]]
(108, 'elbow_position')
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from engine.datasets import Period, SensorStream

__all__ = [
    "SensorSpec",
    "JOINTS",
    "FINGERS",
    "MPL_SENSORS",
    "SENSOR_NAMES",
    "SENSOR_GROUPS",
    "STEP_SECONDS",
    "REST_SECONDS",
    "MOVEMENT_SECONDS",
    "PATTERN_SECONDS",
    "DRIFT_SENSOR",
    "MPLSession",
    "session_periods",
]

STEP_SECONDS = 0.265
REST_SECONDS = 300.0
MOVEMENT_SECONDS = 300.0
PATTERN_SECONDS = 100.0
GRAVITY = 9.81
DRIFT_SENSOR = "wrist_flexion_load"


@dataclass(frozen=True)
class SensorSpec:
    """One sensor: its name, unit, declared physical range ``[low, high]`` and group."""

    name: str
    unit: str
    low: float
    high: float
    group: str


@dataclass(frozen=True)
class _Joint:
    name: str
    low: float  # position range, rad
    high: float
    max_velocity: float  # rad/s
    max_load: float  # N·m
    inertia: float  # kg·m²
    friction: float  # N·m·s/rad


JOINTS: tuple[_Joint, ...] = (
    _Joint("shoulder_flexion", -0.5, 2.5, 1.0, 30.0, 0.35, 1.0),
    _Joint("shoulder_abduction", -0.3, 1.8, 1.0, 30.0, 0.35, 1.0),
    _Joint("humeral_rotation", -1.0, 1.2, 1.0, 10.0, 0.10, 0.5),
    _Joint("elbow", 0.0, 2.4, 1.0, 15.0, 0.12, 0.6),
    _Joint("wrist_rotation", -1.6, 1.6, 1.5, 5.0, 0.01, 0.05),
    _Joint("wrist_deviation", -0.6, 0.6, 1.5, 5.0, 0.01, 0.05),
    _Joint("wrist_flexion", -1.2, 1.2, 1.5, 5.0, 0.01, 0.05),
    _Joint("index_abduction", -0.4, 0.6, 2.0, 2.0, 0.001, 0.01),
    _Joint("index_mcp", 0.0, 1.6, 2.0, 2.0, 0.001, 0.01),
    _Joint("middle_mcp", 0.0, 1.6, 2.0, 2.0, 0.001, 0.01),
    _Joint("ring_mcp", 0.0, 1.6, 2.0, 2.0, 0.001, 0.01),
    _Joint("little_abduction", -0.4, 0.6, 2.0, 2.0, 0.001, 0.01),
    _Joint("little_mcp", 0.0, 1.6, 2.0, 2.0, 0.001, 0.01),
    _Joint("thumb_cmc_abduction", 0.0, 1.4, 2.0, 2.0, 0.001, 0.01),
    _Joint("thumb_cmc_flexion", 0.0, 1.2, 2.0, 2.0, 0.001, 0.01),
    _Joint("thumb_mcp", 0.0, 1.2, 2.0, 2.0, 0.001, 0.01),
    _Joint("thumb_dip", 0.0, 1.2, 2.0, 2.0, 0.001, 0.01),
)
JOINT_INDEX = {joint.name: j for j, joint in enumerate(JOINTS)}
FINGERS = ("thumb", "index", "middle", "ring", "little")
#: The joint whose flexion sets each fingertip's pitch and grip.
FINGER_FLEXION = {
    "thumb": "thumb_mcp",
    "index": "index_mcp",
    "middle": "middle_mcp",
    "ring": "ring_mcp",
    "little": "little_mcp",
}
PADS_PER_FINGER = 5
TEMPERATURE_RANGE = (20.0, 90.0)
ACCEL_RANGE = (-40.0, 40.0)
PRESSURE_RANGE = (0.0, 250.0)
JOINT_QUANTITIES = (("position", "rad"), ("velocity", "rad/s"), ("load", "N·m"), ("temperature", "°C"))


def _joint_specs(joint: _Joint) -> list[SensorSpec]:
    ranges = {
        "position": (joint.low, joint.high),
        "velocity": (-joint.max_velocity, joint.max_velocity),
        "load": (-joint.max_load, joint.max_load),
        "temperature": TEMPERATURE_RANGE,
    }
    return [
        SensorSpec(f"{joint.name}_{quantity}", unit, *ranges[quantity], joint.name)
        for quantity, unit in JOINT_QUANTITIES
    ]


def _build_specs() -> tuple[SensorSpec, ...]:
    specs = [spec for joint in JOINTS for spec in _joint_specs(joint)]
    specs += [
        SensorSpec(f"{finger}_accel_{axis}", "m/s²", *ACCEL_RANGE, "accelerometers")
        for finger in FINGERS
        for axis in "xyz"
    ]
    specs += [
        SensorSpec(f"{finger}_pressure_{pad}", "kPa", *PRESSURE_RANGE, "pressure")
        for finger in FINGERS
        for pad in range(1, PADS_PER_FINGER + 1)
    ]
    return tuple(specs)


MPL_SENSORS: tuple[SensorSpec, ...] = _build_specs()
SENSOR_NAMES: tuple[str, ...] = tuple(spec.name for spec in MPL_SENSORS)
N_JOINTS = len(JOINTS)
ACCEL_OFFSET = 4 * N_JOINTS
PRESSURE_OFFSET = ACCEL_OFFSET + 3 * len(FINGERS)


def _build_groups() -> dict[str, tuple[int, ...]]:
    groups: dict[str, list[int]] = {}
    for index, spec in enumerate(MPL_SENSORS):
        groups.setdefault(spec.group, []).append(index)
    for quantity, _unit in JOINT_QUANTITIES:
        groups[quantity] = [4 * j + JOINT_QUANTITIES.index((quantity, _unit)) for j in range(N_JOINTS)]
    return {name: tuple(indices) for name, indices in groups.items()}


#: Sensor indices by group: one group per joint (its 4 sensors, e.g. ``"elbow"``),
#: ``"accelerometers"`` (15), ``"pressure"`` (25), and by quantity ``"position"``,
#: ``"velocity"``, ``"load"``, ``"temperature"`` (17 each).
SENSOR_GROUPS: dict[str, tuple[int, ...]] = _build_groups()


def _pose(**angles: float) -> dict[str, float]:
    return angles


HOME = _pose(
    shoulder_flexion=0.15, shoulder_abduction=0.1, humeral_rotation=0.0, elbow=1.5,
    wrist_rotation=0.0, wrist_deviation=0.0, wrist_flexion=0.0, index_abduction=0.05,
    index_mcp=0.2, middle_mcp=0.2, ring_mcp=0.2, little_abduction=0.05, little_mcp=0.2,
    thumb_cmc_abduction=0.3, thumb_cmc_flexion=0.2, thumb_mcp=0.2, thumb_dip=0.2,
)
_OPEN_HAND = _pose(
    index_mcp=0.05, middle_mcp=0.05, ring_mcp=0.05, little_mcp=0.05,
    thumb_cmc_flexion=0.1, thumb_mcp=0.05, thumb_dip=0.05,
)
_FINGER_FLEX = {
    "thumb": _pose(thumb_cmc_flexion=0.9, thumb_mcp=0.95, thumb_dip=0.9),
    "index": _pose(index_mcp=1.4),
    "middle": _pose(middle_mcp=1.4),
    "ring": _pose(ring_mcp=1.4),
    "little": _pose(little_mcp=1.4),
}
_WITHDRAWN = _pose(
    shoulder_flexion=0.4, shoulder_abduction=0.2, humeral_rotation=0.0, elbow=1.3,
    wrist_rotation=0.0, wrist_deviation=0.0, wrist_flexion=0.0, index_abduction=0.05,
    index_mcp=0.1, middle_mcp=0.1, ring_mcp=0.1, little_abduction=0.05, little_mcp=0.1,
    thumb_cmc_abduction=0.5, thumb_cmc_flexion=0.1, thumb_mcp=0.1, thumb_dip=0.1,
)


def _pattern_keys() -> list[tuple[float, str, dict[str, float]]]:
    """The 100 s movement pattern: (time in the pattern, key name, joint changes)."""
    keys = [
        (0.0, "home", HOME),
        (9.0, "reach", dict(_OPEN_HAND, shoulder_flexion=0.9, shoulder_abduction=0.3, humeral_rotation=0.2,
                            elbow=0.6, wrist_rotation=0.5, wrist_flexion=0.2, index_abduction=0.25,
                            little_abduction=0.25, thumb_cmc_abduction=1.0)),
        (14.0, "pre-grasp", _pose(shoulder_flexion=1.0, wrist_flexion=0.35, wrist_deviation=0.15)),
        (19.0, "grasp", _pose(index_mcp=1.1, middle_mcp=1.1, ring_mcp=1.1, little_mcp=1.1, index_abduction=0.05,
                              little_abduction=0.05, thumb_cmc_flexion=0.8, thumb_mcp=0.7, thumb_dip=0.6)),
        (25.0, "lift", _pose(shoulder_flexion=1.3, elbow=0.9, wrist_flexion=0.0)),
        (31.0, "transport", _pose(humeral_rotation=0.6, shoulder_abduction=0.6, wrist_rotation=-0.4)),
        (37.0, "place", _pose(shoulder_flexion=1.0, elbow=0.7, wrist_flexion=0.3)),
        (41.0, "release", _OPEN_HAND),
        (47.0, "withdraw", _WITHDRAWN),
    ]
    for k, finger in enumerate(FINGERS):
        keys.append((51.0 + 8 * k, f"flex {finger}", _FINGER_FLEX[finger]))
        keys.append((55.0 + 8 * k, f"extend {finger}", {name: _WITHDRAWN[name] for name in _FINGER_FLEX[finger]}))
    keys.append((94.0, "home", HOME))
    return keys


def _pattern_poses() -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Key times (K,), full key poses (K, 17) and key names of one pattern."""
    pose = np.array([HOME[joint.name] for joint in JOINTS])
    times, poses, names = [], [], []
    for time, name, changes in _pattern_keys():
        pose = pose.copy()
        for joint_name, angle in changes.items():
            pose[JOINT_INDEX[joint_name]] = angle
        times.append(time)
        poses.append(pose)
        names.append(name)
    return np.array(times), np.array(poses), names


PATTERN_TIMES, PATTERN_POSES, PATTERN_KEY_NAMES = _pattern_poses()
#: Fingers at or past these angles touch the object while it is held.
CONTACT_ANGLE = {"thumb": 0.45, "index": 0.8, "middle": 0.8, "ring": 0.8, "little": 0.8}
PAD_GAINS = np.array([300.0, 240.0, 180.0, 120.0, 75.0])  # kPa per rad of flexion past contact


def session_periods(n_steps: int, step_s: float = STEP_SECONDS) -> list[Period]:
    """Rest/movement periods of a session of ``n_steps`` (cut at the end of the stream).

    Period *k* covers the steps whose time ``i * step_s`` lies in its 300 s window.

    Examples
    --------
    >>> [(p.name, p.start, p.stop) for p in session_periods(6792)][:2]
    [('rest 1', 0, 1133), ('movement 1', 1133, 2265)]
    """
    periods = []
    cycle = REST_SECONDS + MOVEMENT_SECONDS
    k = 0
    while True:
        window_start = (k // 2) * cycle + (REST_SECONDS if k % 2 else 0.0)
        window_stop = window_start + (MOVEMENT_SECONDS if k % 2 else REST_SECONDS)
        start = math.ceil(window_start / step_s - 1e-9)
        if start >= n_steps:
            return periods
        stop = min(n_steps, math.ceil(window_stop / step_s - 1e-9))
        periods.append(Period(f"{'movement' if k % 2 else 'rest'} {k // 2 + 1}", start, stop))
        k += 1


def _minimum_jerk(knot_times: np.ndarray, knot_poses: np.ndarray, times: np.ndarray):
    """Position, velocity and acceleration on minimum-jerk segments between knots."""
    segment = np.clip(np.searchsorted(knot_times, times, side="right") - 1, 0, len(knot_times) - 2)
    duration = (knot_times[segment + 1] - knot_times[segment])[:, None]
    s = np.clip((times - knot_times[segment])[:, None] / duration, 0.0, 1.0)
    change = knot_poses[segment + 1] - knot_poses[segment]
    position = knot_poses[segment] + change * (10 * s**3 - 15 * s**4 + 6 * s**5)
    velocity = change / duration * (30 * s**2 - 60 * s**3 + 30 * s**4)
    acceleration = change / duration**2 * (60 * s - 180 * s**2 + 120 * s**3)
    return position, velocity, acceleration


def _first_order_response(target: np.ndarray, initial: np.ndarray, decay: float) -> np.ndarray:
    """``y[0] = initial``, ``y[i+1] = decay * y[i] + (1 - decay) * target[i]``, vectorised.

    Solved exactly in blocks short enough that ``decay ** -block`` stays below e^5.
    """
    n_steps = target.shape[0]
    block = max(1, int(5.0 / max(-math.log(decay), 1e-12)))
    out = np.empty_like(target)
    level = np.asarray(initial, dtype=np.float64)
    for start in range(0, n_steps, block):
        chunk = target[start : start + block]
        k = np.arange(chunk.shape[0])[:, None]
        growth = decay ** (-(k + 1.0))
        summed = np.cumsum(chunk * growth, axis=0) - chunk * growth  # sum over j < k
        out[start : start + len(chunk)] = decay**k * (level + (1 - decay) * summed)
        last = out[start + len(chunk) - 1]
        level = decay * last + (1 - decay) * chunk[-1]
    return out


class MPLSession:
    """Seeded simulator of the paper's MPL session (see the module docstring).

    Parameters
    ----------
    duration_s
        Session length in seconds; ``floor(duration_s / step_s)`` steps (default 30 min:
        6,792 steps). Longer sessions continue the rest/movement cycle.
    step_s
        Seconds between steps.
    seed
        Seeds the pattern jitter and the sensor noise. Same seed, same stream; a longer
        session with the same seed starts with the shorter one's readings.
    noise_scale
        Multiplies every sensor's noise level.
    pattern_jitter
        Multiplies the jitter of key poses and times between repeats (0: exact loops).
    drift_rest
        The rest period (1-based) in which :data:`DRIFT_SENSOR` drifts; ``None``: never.
    drift_fraction
        Total drift over that rest, as a fraction of the sensor's declared range.
    ambient_c
        Ambient temperature in °C.

    Examples
    --------
    >>> session = MPLSession(duration_s=30.0, seed=3)
    >>> a, b = session.generate(), MPLSession(duration_s=30.0, seed=3).generate()
    >>> bool(np.array_equal(a.values, b.values)), session.n_steps
    (True, 113)
    """

    thermal_time_constant_s = 2400.0
    idle_heat_c = 6.0
    effort_heat_c = 40.0

    def __init__(
        self,
        duration_s: float = 1800.0,
        step_s: float = STEP_SECONDS,
        seed: int = 0,
        noise_scale: float = 1.0,
        pattern_jitter: float = 1.0,
        drift_rest: int | None = 3,
        drift_fraction: float = 0.08,
        ambient_c: float = 24.0,
    ):
        self.duration_s = float(duration_s)
        self.step_s = float(step_s)
        self.seed = int(seed)
        self.noise_scale = float(noise_scale)
        self.pattern_jitter = float(pattern_jitter)
        self.drift_rest = drift_rest
        self.drift_fraction = float(drift_fraction)
        self.ambient_c = float(ambient_c)
        self.n_steps = int(math.floor(self.duration_s / self.step_s + 1e-9))

    @property
    def noise_std(self) -> np.ndarray:
        """Standard deviation of the Gaussian noise of each of the 108 sensors."""
        per_joint = [
            [2e-4, 2e-3, 2e-3 * joint.max_load, 0.03] for joint in JOINTS
        ]
        accel = [0.02] * (3 * len(FINGERS))
        pressure = [0.05] * (PADS_PER_FINGER * len(FINGERS))
        return self.noise_scale * np.array([*np.ravel(per_joint), *accel, *pressure])

    def _repeat_keys(self, repeat: int) -> tuple[np.ndarray, np.ndarray]:
        """Key times and poses of pattern repeat ``repeat`` (global count), jittered."""
        rng = np.random.default_rng([self.seed, 1, repeat])
        times = PATTERN_TIMES.copy()
        times[1:] += self.pattern_jitter * rng.uniform(-0.7, 0.7, len(times) - 1)
        poses = PATTERN_POSES.copy()
        is_home = np.array([name == "home" for name in PATTERN_KEY_NAMES])
        jitter = self.pattern_jitter * rng.normal(0.0, 0.04, poses.shape)
        low = np.array([joint.low for joint in JOINTS]) + 0.02
        high = np.array([joint.high for joint in JOINTS]) - 0.02
        poses[~is_home] = np.clip(poses[~is_home] + jitter[~is_home], low, high)
        return times, poses

    def _knots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All knots of the session, and the object-hold windows (start, stop) per repeat."""
        home = PATTERN_POSES[0]
        cycle = REST_SECONDS + MOVEMENT_SECONDS
        n_cycles = int(math.ceil(self.duration_s / cycle)) + 1
        repeats_per_movement = int(round(MOVEMENT_SECONDS / PATTERN_SECONDS))
        knot_times, knot_poses, holds = [], [], []
        pregrasp = PATTERN_KEY_NAMES.index("pre-grasp")
        release = PATTERN_KEY_NAMES.index("release")
        for c in range(n_cycles):
            knot_times.append(c * cycle)
            knot_poses.append(home)
            for r in range(repeats_per_movement):
                start = c * cycle + REST_SECONDS + r * PATTERN_SECONDS
                times, poses = self._repeat_keys(c * repeats_per_movement + r)
                knot_times.extend(start + times)
                knot_poses.extend(poses)
                holds.append((start + times[pregrasp], start + times[release]))
        knot_times.append(n_cycles * cycle)
        knot_poses.append(home)
        return np.array(knot_times), np.array(knot_poses), np.array(holds)

    def _held(self, times: np.ndarray, holds: np.ndarray) -> np.ndarray:
        window = np.clip(np.searchsorted(holds[:, 0], times, side="right") - 1, 0, None)
        return (times >= holds[window, 0]) & (times < holds[window, 1])

    def _contact(self, position: np.ndarray, held: np.ndarray) -> np.ndarray:
        """Flexion past the contact angle of each finger while the object is held (rad)."""
        flexion = np.column_stack([position[:, JOINT_INDEX[FINGER_FLEXION[f]]] for f in FINGERS])
        angles = np.array([CONTACT_ANGLE[f] for f in FINGERS])
        return np.maximum(flexion - angles, 0.0) * held[:, None]

    def _loads(self, q, qd, qdd, contact) -> np.ndarray:
        """Joint loads (N·m): gravity + object weight + inertia + friction + grip reaction."""
        g = GRAVITY
        j = JOINT_INDEX
        hold = np.clip(contact.mean(axis=1) / 0.1, 0.0, 1.0)  # object weight carried
        upper, fore, hand, obj = 2.0, 1.2, 1.0, 0.5  # kg
        upper_len, fore_len = 0.30, 0.27  # m
        upper_pitch = q[:, j["shoulder_flexion"]]
        fore_pitch = upper_pitch + q[:, j["elbow"]]
        hand_pitch = fore_pitch + q[:, j["wrist_flexion"]]
        fore_moment = g * (fore * 0.12 + (hand + obj * hold) * fore_len)
        load = np.zeros_like(q)
        load[:, j["shoulder_flexion"]] = (
            g * (upper * 0.15 + (fore + hand + obj * hold) * upper_len) * np.sin(upper_pitch)
            + fore_moment * np.sin(fore_pitch)
        )
        load[:, j["elbow"]] = fore_moment * np.sin(fore_pitch)
        load[:, j["shoulder_abduction"]] = g * (upper + fore + hand) * 0.2 * np.sin(q[:, j["shoulder_abduction"]])
        load[:, j["humeral_rotation"]] = 0.5 * fore_moment * np.sin(q[:, j["elbow"]]) * np.sin(q[:, j["humeral_rotation"]])
        load[:, j["wrist_rotation"]] = g * (hand * 0.03 + obj * hold * 0.05) * np.sin(q[:, j["wrist_rotation"]])
        load[:, j["wrist_deviation"]] = g * (hand * 0.06 + obj * hold * 0.08) * np.sin(q[:, j["wrist_deviation"]])
        load[:, j["wrist_flexion"]] = g * (hand * 0.06 + obj * hold * 0.1) * np.sin(hand_pitch)
        for k, finger in enumerate(FINGERS):
            flexion = j[FINGER_FLEXION[finger]]
            load[:, flexion] += g * 0.02 * 0.04 * np.sin(hand_pitch + q[:, flexion]) + 2.0 * contact[:, k]
        for joint_name in ("thumb_cmc_flexion", "thumb_dip"):
            load[:, j[joint_name]] += 1.0 * contact[:, FINGERS.index("thumb")]
        inertia = np.array([joint.inertia for joint in JOINTS])
        friction = np.array([joint.friction for joint in JOINTS])
        return load + inertia * qdd + friction * qd

    def _temperatures(self, load, qd, rng_initial) -> np.ndarray:
        """First-order thermal response of each motor to its effort (°C)."""
        max_load = np.array([joint.max_load for joint in JOINTS])
        max_velocity = np.array([joint.max_velocity for joint in JOINTS])
        effort = np.abs(load) / max_load + 6.0 * np.abs(qd) / max_velocity
        target = self.ambient_c + self.idle_heat_c + self.effort_heat_c * effort
        decay = math.exp(-self.step_s / self.thermal_time_constant_s)
        initial = self.ambient_c + rng_initial.uniform(0.0, 1.0, N_JOINTS)
        return _first_order_response(target, initial, decay)

    def _accelerations(self, q, qd, qdd) -> np.ndarray:
        """Fingertip accelerometers (m/s²): gravity in the fingertip frame + motion."""
        j = JOINT_INDEX
        arm_pitch = q[:, j["shoulder_flexion"]] + q[:, j["elbow"]] + q[:, j["wrist_flexion"]]
        arm_pitch_rate = qd[:, j["shoulder_flexion"]] + qd[:, j["elbow"]] + qd[:, j["wrist_flexion"]]
        roll = q[:, j["wrist_rotation"]] + q[:, j["humeral_rotation"]]
        tangential = 0.6 * (qdd[:, j["shoulder_flexion"]] + qdd[:, j["elbow"]]) + 0.18 * qdd[:, j["wrist_flexion"]]
        centripetal = 0.3 * qd[:, j["shoulder_flexion"]] ** 2 + 0.4 * arm_pitch_rate**2
        lateral = 0.2 * qdd[:, j["shoulder_abduction"]] + 0.1 * (qdd[:, j["wrist_rotation"]] + qdd[:, j["humeral_rotation"]])
        axes = []
        for finger in FINGERS:
            flexion = j[FINGER_FLEXION[finger]]
            pitch = arm_pitch + q[:, flexion]
            axes.append(-GRAVITY * np.sin(pitch) + tangential + 0.05 * qdd[:, flexion])
            axes.append(GRAVITY * np.cos(pitch) * np.sin(roll) + lateral)
            axes.append(-GRAVITY * np.cos(pitch) * np.cos(roll) - centripetal - 0.05 * qd[:, flexion] ** 2)
        return np.column_stack(axes)

    def _drift(self, times: np.ndarray) -> np.ndarray:
        """The drift sensor's added offset: a ramp over rest ``drift_rest``, then held."""
        if self.drift_rest is None:
            return np.zeros_like(times)
        spec = MPL_SENSORS[SENSOR_NAMES.index(DRIFT_SENSOR)]
        total = self.drift_fraction * (spec.high - spec.low)
        window_start = (self.drift_rest - 1) * (REST_SECONDS + MOVEMENT_SECONDS)
        ramp = np.clip((times - window_start) / REST_SECONDS, 0.0, 1.0)
        return total * ramp

    def generate(self) -> SensorStream:
        """Generate the session: a :class:`~engine.datasets.SensorStream` of 108 sensors."""
        times = np.arange(self.n_steps) * self.step_s
        periods = session_periods(self.n_steps, self.step_s)
        knot_times, knot_poses, holds = self._knots()
        q, qd, qdd = _minimum_jerk(knot_times, knot_poses, times)
        contact = self._contact(q, self._held(times, holds))
        load = self._loads(q, qd, qdd, contact)
        temperature = self._temperatures(load, qd, np.random.default_rng([self.seed, 3]))
        joint_block = np.stack([q, qd, load, temperature], axis=2).reshape(self.n_steps, 4 * N_JOINTS)
        pressure = (contact[:, :, None] * PAD_GAINS[None, None, :]).reshape(self.n_steps, -1)
        clean = np.hstack([joint_block, self._accelerations(q, qd, qdd), pressure])
        clean[:, SENSOR_NAMES.index(DRIFT_SENSOR)] += self._drift(times)
        noise = np.random.default_rng([self.seed, 2]).standard_normal((self.n_steps, len(MPL_SENSORS)))
        values = clean + noise * self.noise_std
        values[:, PRESSURE_OFFSET:] = np.maximum(values[:, PRESSURE_OFFSET:], 0.0)
        units = tuple(spec.unit for spec in MPL_SENSORS)
        return SensorStream(values, times, SENSOR_NAMES, periods, units)
