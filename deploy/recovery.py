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
- **Settle.** A motion that would turn a wheel straight from one direction
  to the other (a spin after a reverse, FORWARD after a spin) is preceded
  by one period of STOP. Motors are spared the double stall current, and
  the firmware's reversal dead time never has to act, so the car moves as
  the simulator's drive model says.

:class:`Recovery` runs any number of cars at once (numpy arrays of one row a
car): the vector env in training and evaluation, and one car on the Pi. It
is told each step's readings, the shield's allowed actions and the policy's
choice, and returns the Motion each car makes; its settings are a
:class:`~echodrive.deploy.recovery_config.RecoveryConfig`. numpy and the
layout only: on the car's path.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.layout import (
    DEFAULT_MOTION_DUTY_PERMILLE,
    NUM_SENSORS,
    SENSOR_ANGLES_DEG,
    Action,
    Motion,
    reverses_a_wheel,
)

__all__ = [
    "FRONT_SENSORS",
    "Phase",
    "RecoveringPolicy",
    "Recovery",
    "RecoveryEvent",
]

#: The sensors whose readings say "the way ahead is clear" (-60 .. 60 degrees).
FRONT_SENSORS: tuple[int, ...] = tuple(i for i, a in enumerate(SENSOR_ANGLES_DEG) if abs(a) <= 60)
_RIGHT = [i for i, a in enumerate(SENSOR_ANGLES_DEG) if a < 0]
_LEFT = [i for i, a in enumerate(SENSOR_ANGLES_DEG) if a > 0]
#: Directions of the look-around kept from a spin: one bin per this many degrees.
_BIN_DEG = 5
_BINS = 360 // _BIN_DEG
_FORWARD, _STOP = int(Action.FORWARD), int(Action.STOP)
_MOTIONS = len(DEFAULT_MOTION_DUTY_PERMILLE)
#: [before, after]: the motion pair turns a wheel straight from one direction to the other.
_REVERSES = np.array(
    [[reverses_a_wheel(a, b) for b in range(_MOTIONS)] for a in range(_MOTIONS)], dtype=bool
)


class Phase(enum.IntEnum):
    """What a car's recovery is doing."""

    OFF = 0  # the policy drives
    SPIN = 1
    REVERSE = 2
    WAIT = 3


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
        self.last_motion = np.full(n, _STOP, dtype=np.int64)  # the Motion made last step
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
        """Forget the recovery state of ``cars`` (all by default); the counters stay, and so
        does the last motion made (the motors may still be turning)."""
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
                motion[_REVERSES[self.last_motion, motion]] = Motion.STOP  # settle
                self.last_motion = motion.copy()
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
        settle = _REVERSES[self.last_motion, motion]  # a period at rest before a reversal
        motion[settle] = Motion.STOP
        on = self.phase != Phase.OFF
        self.elapsed += on & ~settle
        self.hold = np.maximum(self.hold - (on & ~settle), 0)
        self.steps_active += on
        turning = spin & ~settle
        self.turned[turning] += self.spin_dir[turning] * self._spin_step_rad
        self.last_motion = motion.copy()
        return motion

    def step_one(self, ranges_m, allowed, action: int) -> int:
        """:meth:`step` for a single car on plain Python values: the car's per-cycle path.

        A driving car that moves with moves allowed only restarts its counts,
        which needs no arrays; anything else is :meth:`step`.
        """
        moving = action != _STOP and (allowed[0] or allowed[2] or allowed[3])
        if moving and not self.phase[0] and self.last_motion[0] < len(Action):
            self.events = []
            self.blocked[0] = self.idle[0] = 0
            self.last_motion[0] = action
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
