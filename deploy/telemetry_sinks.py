"""Where the runtime's telemetry goes: one writer, or several that get every record.

The control loop writes to one :class:`TelemetrySink`. ``echodrive run
--telemetry FILE.jsonl --mcap FILE.mcap`` gives it a :class:`TelemetryTee`
of the JSON-lines writer (:mod:`echodrive.deploy.telemetry`) and the MCAP
writer (:mod:`echodrive.deploy.telemetry_mcap`), which share one run header
and so one clock: a record's ``t_s`` is the same number in both files.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol


class TelemetrySink(Protocol):
    """What the control loop and ``echodrive run`` need of a telemetry writer."""

    header: dict  # the run's header record

    def now_s(self) -> float: ...

    def write_cycle(
        self,
        t_s: float,
        device_time_us: int,
        seq: int,
        ranges_mm: Sequence[int],
        action: int,
        q_values: Sequence[float] | None,
        latency_us: float,
        motion: int | None = None,
        duty_permille: tuple[int, int] | None = None,
    ) -> None: ...

    def write_event(self, t_s: float, kind: str, **fields) -> None: ...

    def request_reopen(self) -> None: ...

    def close(self) -> None: ...


class TelemetryTee:
    """Several writers as one sink; the first one's clock is the run's clock.

    A failure of one writer does not cost the others their record or their
    close: every writer gets it, then the first error is raised.
    """

    def __init__(self, sinks: Sequence[TelemetrySink]) -> None:
        if not sinks:
            raise ValueError("a TelemetryTee needs at least one writer")
        self.sinks = tuple(sinks)
        self.header = self.sinks[0].header

    def now_s(self) -> float:
        return self.sinks[0].now_s()

    def write_cycle(self, *args, **kwargs) -> None:
        self._each("write_cycle", *args, **kwargs)

    def write_event(self, t_s: float, kind: str, **fields) -> None:
        self._each("write_event", t_s, kind, **fields)

    def request_reopen(self) -> None:
        """Signal-safe, as each writer's own."""
        for sink in self.sinks:
            sink.request_reopen()

    def close(self) -> None:
        self._each("close")

    def _each(self, method: str, *args, **kwargs) -> None:
        first: BaseException | None = None
        for sink in self.sinks:
            try:
                getattr(sink, method)(*args, **kwargs)
            except Exception as exc:
                first = first or exc
        if first is not None:
            raise first

    def __enter__(self) -> TelemetryTee:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
