"""A Zenoh-only listener of fleet-fdi: alarms and filter health, no HTTP.

Embed it in another program::

    from clients.listener import Listener
    from fdi_service.zenoh_config import zenoh_config
    import zenoh

    with zenoh.open(zenoh_config(connect=["tcp/127.0.0.1:7447"])) as s:
        with Listener(s, "default", on_alarm=print, on_health=print) as lis:
            print(lis.current())        # the health now, from the service's queryable
            ...                         # callbacks run on Zenoh's threads; keep them short

``fdi listen`` prints what it receives, one line (or one JSON object) per message.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from fdi_service.schema import AlarmEvent, FilterHealth, FleetNotice

log = logging.getLogger(__name__)
#: alarms remembered to skip a repeat (a standby that took over puts the last ones again)
SEEN = 4096
_M = TypeVar("_M", bound=BaseModel)


class Listener:
    """Subscribes to ``fdi/{fleet}/alarms/**`` and ``fdi/{fleet}/health/*``.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the caller owns it).
    fleet : str
        Fleet id, or ``*`` for every fleet.
    on_alarm, on_health, on_notice : callables, optional
        Called with each AlarmEvent / FilterHealth / FleetNotice (on ``alarms/notice``: a
        changed descriptor, a second source) on a Zenoh thread.

    Attributes
    ----------
    invalid : int
        Messages on those keys that did not parse (logged, skipped).
    repeated : int
        Alarms skipped as repeats of one already passed on (the same ``alarm_id``: a
        standby aggregator that took over puts the last alarms again).
    """

    def __init__(
        self,
        session: Any,
        fleet: str = "default",
        *,
        on_alarm: Callable[[AlarmEvent], None] | None = None,
        on_health: Callable[[FilterHealth], None] | None = None,
        on_notice: Callable[[FleetNotice], None] | None = None,
    ) -> None:
        self.session = session
        self.fleet = fleet
        self.on_alarm = on_alarm
        #: the ids of the last SEEN alarms (AlarmEvent.alarm_id): a repeated one is skipped
        self._seen: dict[str, None] = {}
        self.repeated = 0
        self.on_health = on_health
        self.on_notice = on_notice
        self.invalid = 0
        self._subs: list[Any] = []

    def __enter__(self) -> Listener:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        f = self.fleet
        self._subs = [
            self.session.declare_subscriber(f"fdi/{f}/alarms/**", self._alarm),
            self.session.declare_subscriber(f"fdi/{f}/health/*", self._health),
        ]

    def stop(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []

    def current(self, timeout: float = 5.0) -> list[FilterHealth]:
        """Every filter's health now, from the service's queryable (fleet, filter order)."""
        out = []
        for r in self.session.get(f"fdi/{self.fleet}/health/**", timeout=timeout):
            if r.ok is not None and (h := self._parse(FilterHealth, r.ok)) is not None:
                out.append(h)
        return sorted(out, key=lambda h: (h.fleet, h.filter_id))

    def _parse(self, model: type[_M], sample: Any) -> _M | None:
        """The sample's payload as ``model``, or None (counted and logged) if it does not parse."""
        try:
            return model.model_validate_json(sample.payload.to_bytes())
        except ValidationError as exc:
            self.invalid += 1
            log.warning("skipping a message that does not parse: %s", str(exc).splitlines()[0])
            return None

    def _alarm(self, sample: Any) -> None:
        if str(sample.key_expr).endswith("/notice"):
            n = self._parse(FleetNotice, sample)
            if n is not None and self.on_notice is not None:
                self.on_notice(n)
            return
        ev = self._parse(AlarmEvent, sample)
        if ev is None:
            return
        if ev.alarm_id in self._seen:  # a standby that took over put it again
            self.repeated += 1
            return
        self._seen[ev.alarm_id] = None
        if len(self._seen) > SEEN:
            self._seen.pop(next(iter(self._seen)))
        if self.on_alarm is not None:
            self.on_alarm(ev)

    def _health(self, sample: Any) -> None:
        h = self._parse(FilterHealth, sample)
        if h is not None and self.on_health is not None:
            self.on_health(h)
