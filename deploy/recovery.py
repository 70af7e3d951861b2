"""Recovery manoeuvres: what the car does when its policy is stuck.

The learned policy and its shield decide every move while they can. When
they cannot, this layer takes over, as Nav2's behaviour server does with
Spin, BackUp and Wait when a robot's progress fails:

- **Trigger.** The shield has allowed only STOP for ``blocked_s`` (the car is
  alongside a wall and no move of the paper's four keeps its margin), or the
  car has stood with moves allowed for ``idle_s``, longer than waiting for
  traffic needs (a standoff, or a policy that will not go on where it is).
- **Spin.** Turn on the spot toward the side with more room (the summed
  readings of the three sensors on each side), until the way ahead is clear.
  The car is a disc turning about its centre, so a spin brings it no nearer
  to anything standing; it stops after ``spin_max_s`` (a full turn). A car
  that stood with the way ahead clear turns at least ``idle_turn_rad``
  first: what it needs is a new view.
- **Reverse.** Where a full turn found no clear way ahead, back up at most
  ``reverse_m``, slowly. No sensor looks behind the car: the way back is
  judged on what the front sensors saw of it while the car spun (a reading
  per direction, kept from the spin), and a reverse is made only where that
  keeps ``margin_m`` from everything seen. Otherwise, or once reversed, the
  car waits ``wait_s`` and spins again.
- **Hand back.** When the five front sensors read more than ``clear_m`` and
  the shield allows FORWARD, the policy drives again. Handing back at the
  first allowed FORWARD drives block corners into the gaps between the
  sensor cones; the clear fan ahead does not.

:class:`Recovery` runs any number of cars at once (numpy arrays of one row a
car): the vector env in training and evaluation, and one car on the Pi. It
is told each step's readings, the shield's allowed actions and the policy's
choice, and returns the Motion each car makes. numpy and the layout only:
on the car's path.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, SENSOR_ANGLES_DEG, Action, Motion

__all__ = [
    "FRONT_SENSORS",
    "Phase",
    "RecoveringPolicy",
    "Recovery",
    "RecoveryConfig",
    "RecoveryEvent",
    "recovery_of",
]

#: The sensors whose readings say "the way ahead is clear" (-60 .. 60 degrees).
FRONT_SENSORS: tuple[int, ...] = tuple(i for i, a in enumerate(SENSOR_ANGLES_DEG) if abs(a) <= 60)
_RIGHT = [i for i, a in enumerate(SENSOR_ANGLES_DEG) if a < 0]
_LEFT = [i for i, a in enumerate(SENSOR_ANGLES_DEG) if a > 0]
#: Directions of the look-around kept from a spin: one bin per this many degrees.
_BIN_DEG = 5
_BINS = 360 // _BIN_DEG
_FORWARD, _STOP = int(Action.FORWARD), int(Action.STOP)
#: Metadata key of the recovery's settings in an exported model (``deploy/model_format.py``).
RECOVERY_KEY = "recovery"


class Phase(enum.IntEnum):
    """What a car's recovery is doing."""

    OFF = 0  # the policy drives
    SPIN = 1
    REVERSE = 2
    WAIT = 3


@dataclass(frozen=True)
class RecoveryConfig:
    """The recovery's trigger, manoeuvres and hand-back, and the car they move.

    The car's fields (``radius_m``, ``period_s``, ``spin_rate_radps``,
    ``reverse_speed_mps``, ``beam_width_deg``) come from the model it drives
    with: the simulator's car in training, the exported model's metadata on
    the car. The rest can be overridden in the car's config.
    """

    radius_m: float  # [m] the car as a disc; the sensors sit on its rim
    period_s: float  # [s] one control period: one sweep of the sensors
    spin_rate_radps: float  # [rad/s] of SPIN_LEFT and SPIN_RIGHT
    reverse_speed_mps: float  # [m/s] of REVERSE (magnitude)
    beam_width_deg: float = 15.0  # [deg] full cone of one sensor
    blocked_s: float = 1.0  # [s] of only STOP allowed before the car spins
    idle_s: float = 20.0  # [s] standing with moves allowed before the car spins
    idle_turn_rad: float = math.pi / 2  # [rad] an idle car turns at least this far
    clear_m: float = 0.8  # [m] the five front sensors must read beyond this to hand back
    spin_max_s: float | None = None  # [s] longest spin; None: one full turn
    reverse_m: float = 0.5  # [m] longest reverse
    margin_m: float = 0.15  # [m] a reverse keeps this from everything the spin saw
    wait_s: float = 2.0  # [s] standing still before the next spin when nothing helped

    #: Fields the car's config may override (the rest describe the car itself).
    TUNABLE = (
        "blocked_s", "idle_s", "idle_turn_rad", "clear_m", "spin_max_s", "reverse_m", "margin_m",
        "wait_s",
    )  # fmt: skip

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name == "spin_max_s":
                continue
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value < 0:
                raise ConfigError(f"recovery.{f.name} must be a number >= 0, got {value!r}")
        for name in ("radius_m", "period_s", "spin_rate_radps", "reverse_speed_mps"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"recovery.{name} must be > 0, got {getattr(self, name)!r}")
        if self.clear_m >= RANGE_MAX_M:
            raise ConfigError(f"recovery.clear_m must be below {RANGE_MAX_M} m")

    def steps(self, seconds: float) -> int:
        """``seconds`` as whole control periods (at least 1)."""
        return max(1, round(seconds / self.period_s))

    @property
    def spin_steps(self) -> int:
        full = 2.0 * math.pi / self.spin_rate_radps
        return self.steps(full if self.spin_max_s is None else self.spin_max_s)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: object, source: str) -> RecoveryConfig:
        """The config in ``data`` (``to_json``'s dict); ConfigError naming ``source``."""
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: recovery must be an object of its settings")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown recovery setting(s) {', '.join(unknown)}")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(f"{source}: recovery: {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def overridden(self, **changes: Any) -> RecoveryConfig:
        """A copy with some :attr:`TUNABLE` settings changed (the car's config)."""
        bad = sorted(set(changes) - set(self.TUNABLE))
        if bad:
            raise ConfigError(f"recovery: {', '.join(bad)} cannot be set; use {self.TUNABLE}")
        return replace(self, **changes)


def recovery_of(metadata: dict[str, Any], path: object) -> RecoveryConfig | None:
    """The recovery settings a model file brings (None: exported without them)."""
    if RECOVERY_KEY not in metadata:
        return None
    try:
        return RecoveryConfig.from_json(metadata[RECOVERY_KEY], f"metadata field {RECOVERY_KEY!r}")
    except ConfigError as exc:
        raise ModelFormatError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class RecoveryEvent:
    """One change of a car's recovery, for telemetry: a start, a manoeuvre, an end."""

    car: int  # row of the batch
    kind: str  # "start", "manoeuvre" or "end"
    phase: Phase  # what the car does from this step on
    reason: str  # start: "blocked" | "idle"; manoeuvre: why this one; end: "clear" | "reset"


class Recovery:
    """The recovery state of ``num_cars`` cars, stepped once per control period.

    Call :meth:`step` with each step's readings, allowed actions and policy
    actions; it returns the Motion of every car. :meth:`reset` forgets the
    state of some cars (a new episode, a reconnect, a gap in the sensor frames).
    """

    def __init__(self, config: RecoveryConfig, num_cars: int = 1) -> None:
        self.config = c = config
        self.num_cars = n = int(num_cars)
        self._blocked_steps, self._idle_steps = c.steps(c.blocked_s), c.steps(c.idle_s)
        self._spin_steps, self._wait_steps = c.spin_steps, c.steps(c.wait_s)
        self._reverse_steps = c.steps(c.reverse_m / c.reverse_speed_mps)
        self._spin_step_rad = c.spin_rate_radps * c.period_s
        self._idle_turn_steps = math.ceil(c.idle_turn_rad / self._spin_step_rad - 1e-9)
        self.phase = np.zeros(n, dtype=np.int8)
        self.blocked = np.zeros(n, dtype=np.int64)  # steps in a row with only STOP allowed
        self.idle = np.zeros(n, dtype=np.int64)  # steps in a row standing with moves allowed
        self.elapsed = np.zeros(n, dtype=np.int64)  # steps in the current manoeuvre
        self.hold = np.zeros(n, dtype=np.int64)  # steps before the recovery may hand back
        self.spin_dir = np.ones(n, dtype=np.int8)  # +1 counter-clockwise (left), -1 right
        self.turned = np.zeros(n)  # [rad] signed turn of the current spin
        self.reversed_once = np.zeros(n, dtype=bool)  # this recovery has backed up already
        #: [m] nearest reading seen per direction (bins of the heading at the spin's start)
        self.look = np.zeros((n, _BINS))
        # Counters of the whole run, per car.
        self.started = np.zeros(n, dtype=np.int64)
        self.spins = np.zeros(n, dtype=np.int64)
        self.reverses = np.zeros(n, dtype=np.int64)
        self.waits = np.zeros(n, dtype=np.int64)
        self.steps_active = np.zeros(n, dtype=np.int64)
        self.events: list[RecoveryEvent] = []  # the last step's
        half = math.radians(c.beam_width_deg) / 2
        self._sensor_rad = np.radians(np.asarray(SENSOR_ANGLES_DEG))
        self._cone_bins = math.ceil(math.degrees(half) / _BIN_DEG)
        centres = (np.arange(_BINS) + 0.5) * math.radians(_BIN_DEG)
        self._bin_dir = np.stack([np.cos(centres), np.sin(centres)], axis=1)  # (B, 2)

    @property
    def active(self) -> np.ndarray:
        """bool ``(N,)``: cars whose motion the recovery chooses this step."""
        return self.phase != Phase.OFF

    def phase_name(self, car: int) -> str:
        """What car ``car`` is doing, for a person: ``spin left``, ``reverse``, ``wait``, ``off``."""
        phase = Phase(int(self.phase[car]))
        if phase == Phase.SPIN:
            return "spin left" if self.spin_dir[car] > 0 else "spin right"
        return phase.name.lower()

    def counts(self) -> dict[str, int]:
        """The run's totals over every car: recoveries started, manoeuvres, steps taken over."""
        return {
            "started": int(self.started.sum()),
            "spins": int(self.spins.sum()),
            "reverses": int(self.reverses.sum()),
            "waits": int(self.waits.sum()),
            "steps_active": int(self.steps_active.sum()),
        }

    def reset(self, cars: np.ndarray | None = None) -> None:
        """Forget the recovery state of ``cars`` (all by default); the counters stay."""
        rows = np.arange(self.num_cars) if cars is None else np.asarray(cars, dtype=np.int64)
        for car in rows[self.phase[rows] != Phase.OFF].tolist():
            self.events.append(RecoveryEvent(car, "end", Phase.OFF, "reset"))
        self.phase[rows] = Phase.OFF
        self.blocked[rows] = 0
        self.idle[rows] = 0
        self.elapsed[rows] = 0
        self.hold[rows] = 0

    def step(self, ranges_m: np.ndarray, allowed: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The Motion ``(N,)`` int64 of every car this step.

        Args:
            ranges_m: ``(N, 7)`` readings [m] (no echo as ``RANGE_MAX_M``).
            allowed: ``(N, 4)`` bool, the actions the policy's shield allows.
            actions: ``(N,)`` the policy's choices.
        """
        self.events = []
        allowed = np.asarray(allowed, dtype=bool)
        motion = np.array(actions, dtype=np.int64)
        # Only STOP allowed: no moving action is (STOP always is).
        only_stop = allowed.sum(axis=1) <= 1
        standing = (motion == _STOP) & ~only_stop
        if not self.phase.any():  # every car drives: count, and start where a count runs out
            self.blocked = np.where(only_stop, self.blocked + 1, 0)
            self.idle = np.where(standing, self.idle + 1, 0)
            if (self.blocked < self._blocked_steps).all() and (self.idle < self._idle_steps).all():
                return motion
            r = np.asarray(ranges_m, dtype=np.float64)
            self._start(r)
        else:
            r = np.asarray(ranges_m, dtype=np.float64)
            clear = self._clear(r, allowed)
            off = self.phase == Phase.OFF
            self.blocked = np.where(off & only_stop, self.blocked + 1, 0)
            self.idle = np.where(off & standing, self.idle + 1, 0)
            self._start(r)
            self._hand_back(clear)
        self._advance(r)
        spin = self.phase == Phase.SPIN
        motion[spin] = np.where(self.spin_dir[spin] > 0, Motion.SPIN_LEFT, Motion.SPIN_RIGHT)
        motion[self.phase == Phase.REVERSE] = Motion.REVERSE
        motion[self.phase == Phase.WAIT] = Motion.STOP
        on = self.phase != Phase.OFF
        self.elapsed += on
        self.hold = np.maximum(self.hold - on, 0)
        self.steps_active += on
        self.turned[spin] += self.spin_dir[spin] * self._spin_step_rad
        return motion

    def step_one(self, ranges_m, allowed, action: int) -> int:
        """:meth:`step` for a single car on plain Python values: the car's per-cycle path.

        A driving car that moves with moves allowed only restarts its counts,
        which needs no arrays; anything else is :meth:`step`.
        """
        if not self.phase[0] and action != _STOP and (allowed[0] or allowed[2] or allowed[3]):
            self.events = []
            self.blocked[0] = self.idle[0] = 0
            return action
        return int(self.step(np.array([ranges_m]), np.array([allowed]), np.array([action]))[0])

    def _clear(self, ranges_m, allowed: np.ndarray) -> np.ndarray:
        """bool ``(N,)``: the five front sensors read beyond ``clear_m`` and FORWARD is allowed."""
        front = np.asarray(ranges_m)[:, FRONT_SENSORS]
        return (front > self.config.clear_m).all(axis=1) & allowed[:, _FORWARD]

    # -- the state machine ---------------------------------------------------

    def _start(self, r: np.ndarray) -> None:
        """Start a spin for driving cars whose blocked or idle count has run out."""
        off = self.phase == Phase.OFF
        why_blocked = self.blocked >= self._blocked_steps
        start = np.flatnonzero(off & (why_blocked | (self.idle >= self._idle_steps)))
        if not start.size:
            return
        self.started[start] += 1
        self.reversed_once[start] = False
        self.hold[start] = np.where(why_blocked[start], 0, self._idle_turn_steps)
        for car in start.tolist():
            why = "blocked" if why_blocked[car] else "idle"
            self.events.append(RecoveryEvent(car, "start", Phase.SPIN, why))
        self._begin_spin(start, r)

    def _begin_spin(self, cars: np.ndarray, r: np.ndarray) -> None:
        """Spin toward the side with more room, with a fresh look-around."""
        left_room = r[cars][:, _LEFT].sum(axis=1)
        right_room = r[cars][:, _RIGHT].sum(axis=1)
        self.spin_dir[cars] = np.where(left_room >= right_room, 1, -1)
        self.phase[cars] = Phase.SPIN
        self.elapsed[cars] = 0
        self.turned[cars] = 0.0
        self.look[cars] = 0.0
        self.spins[cars] += 1
        self.blocked[cars] = 0
        self.idle[cars] = 0

    def _hand_back(self, clear: np.ndarray) -> None:
        done = np.flatnonzero((self.phase != Phase.OFF) & clear & (self.hold == 0))
        if not done.size:
            return
        self.phase[done] = Phase.OFF
        self.elapsed[done] = 0
        for car in done.tolist():
            self.events.append(RecoveryEvent(car, "end", Phase.OFF, "clear"))

    def _advance(self, r: np.ndarray) -> None:
        """Record what spinning cars see; switch manoeuvres that are spent."""
        spin = np.flatnonzero(self.phase == Phase.SPIN)
        if spin.size:
            self._remember(spin, r)
            spent = spin[self.elapsed[spin] >= self._spin_steps]
            if spent.size:
                self._after_spin(spent)
        rev = np.flatnonzero(self.phase == Phase.REVERSE)
        spent = rev[self.elapsed[rev] >= self._reverse_steps]
        if spent.size:  # a fresh look from where the reverse ended
            self._begin_spin(spent, r)
            self._announce(spent, Phase.SPIN, "reversed")
        wait = np.flatnonzero(self.phase == Phase.WAIT)
        spent = wait[self.elapsed[wait] >= self._wait_steps]
        if spent.size:
            self.reversed_once[spent] = False
            self._begin_spin(spent, r)
            self._announce(spent, Phase.SPIN, "waited")

    def _after_spin(self, cars: np.ndarray) -> None:
        """A full spin found no clear way: back up where the look-around allows it, else wait."""
        can = ~self.reversed_once[cars] & self._rear_clear(cars)
        back, wait = cars[can], cars[~can]
        if back.size:
            self.reversed_once[back] = True
            self.reverses[back] += 1
            self.phase[back] = Phase.REVERSE
            self.elapsed[back] = 0
            self._announce(back, Phase.REVERSE, "no way ahead; clear behind")
        if wait.size:
            self.waits[wait] += 1
            self.phase[wait] = Phase.WAIT
            self.elapsed[wait] = 0
            self._announce(wait, Phase.WAIT, "no way ahead or behind")

    def _announce(self, cars: np.ndarray, phase: Phase, reason: str) -> None:
        for car in cars.tolist():
            self.events.append(RecoveryEvent(car, "manoeuvre", phase, reason))

    # -- the look-around -----------------------------------------------------

    def _remember(self, cars: np.ndarray, r: np.ndarray) -> None:
        """Keep each reading of spinning cars in its direction's bins (nearest wins).

        Directions are relative to the heading at the spin's start; a reading
        covers every bin its cone overlaps.
        """
        direction = self.turned[cars, None] + self._sensor_rad[None, :]  # (C, 7) [rad]
        centre = np.floor(np.mod(direction, 2 * math.pi) / math.radians(_BIN_DEG)).astype(np.int64)
        rows = np.repeat(np.arange(cars.size), NUM_SENSORS)
        for k in range(-self._cone_bins, self._cone_bins + 1):
            b = np.mod(centre + k, _BINS).reshape(-1)
            seen = self.look[cars[rows], b]
            value = r[cars].reshape(-1)
            first = seen == 0.0
            self.look[cars[rows], b] = np.where(first, value, np.minimum(seen, value))

    def _rear_clear(self, cars: np.ndarray) -> np.ndarray:
        """bool: backing up ``reverse_m`` keeps ``margin_m`` from every point the spin saw.

        A reading ``r`` in bin direction ``u`` puts an obstacle at ``(radius +
        r) u`` from the centre, which does not move in a spin. A bin never seen
        (a reading of 0) blocks, so does any point the reverse would come too
        near; points ahead of the car's side line never get nearer.
        """
        c = self.config
        heading = self.turned[cars]  # [rad] relative to the spin's start
        back = np.stack([-np.cos(heading), -np.sin(heading)], axis=1)  # (C, 2)
        reach = c.radius_m + self.look[cars]  # (C, B)
        along = reach * (self._bin_dir @ back.T).T  # (C, B) projection on the way back
        t = np.clip(along, 0.0, c.reverse_m)
        nearest2 = reach * reach - 2.0 * t * along + t * t
        keep = c.radius_m + c.margin_m
        seen = self.look[cars] > 0.0
        return (seen & (nearest2 >= keep * keep)).all(axis=1)


class RecoveringPolicy:
    """A batch policy, its shield and the recovery above it: readings -> Motions.

    What evaluation, the benchmarks and the sim window drive. Call it with
    ``(N, 7)`` readings [m] each step; :meth:`reset` the rows whose episode
    ended. The recovery is sized on the first call.

    Args:
        act_batch: readings ``(N, 7)`` -> the policy's actions ``(N,)`` (its shield applied).
        shield: the policy's ``(4, 7)`` shield table [m] (``deploy.shield``).
        config: the recovery's settings.
    """

    #: The actions it returns include the manoeuvres (``sim.rollout`` widens the env's).
    manoeuvres = True

    def __init__(self, act_batch, shield: np.ndarray, config: RecoveryConfig) -> None:
        from echodrive.deploy.shield import allowed_actions

        self._act, self._allowed = act_batch, allowed_actions
        self.shield = np.asarray(shield, dtype=np.float32)
        self.config = config
        self.recovery: Recovery | None = None
        #: ``(N,)`` the recovery's Phase of the motions last returned (kept across a reset).
        self.last_phase: np.ndarray | None = None

    def __call__(self, ranges_m: np.ndarray) -> np.ndarray:
        actions = np.asarray(self._act(ranges_m), dtype=np.int64)
        if self.recovery is None:
            self.recovery = Recovery(self.config, len(actions))
        motions = self.recovery.step(ranges_m, self._allowed(ranges_m, self.shield), actions)
        self.last_phase = self.recovery.phase.copy()
        return motions

    def reset(self, rows: np.ndarray) -> None:
        """New episodes in ``rows``: their recovery starts afresh."""
        if self.recovery is not None:
            self.recovery.reset(rows)
