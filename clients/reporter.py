"""Bring your own filters: publish a local filter's descriptor and estimate batches to
fleet-fdi from numpy arrays.

A :class:`Reporter` stands for one local filter of a grid. It validates the descriptor
(FilterDescriptor, the same model the service reads), announces it (a put, and a queryable
that answers the service's descriptor queries), and checks every batch with the service's own
decoder before sending, so a wrong shape, a NaN, a covariance that is not positive definite
or a duplicate ship id is a :class:`ReportError` here, with the reason, instead of a silent
drop there::

    import zenoh
    from clients.reporter import Reporter
    from fdi_service.zenoh_config import zenoh_config

    with zenoh.open(zenoh_config(connect=["tcp/127.0.0.1:7447"])) as s:
        with Reporter(s, descriptor) as rep:          # a FilterDescriptor or its dict
            for k in range(steps):
                ...                                    # run the filter one step
                rep.publish(k, k * ts, ship_ids, track_age, y_pred, innovation, S, u, z)

Arrays per ship (n rows, SI units, angles in rad), in the channels the descriptor declares
(``outputs``: e.g. x, y or x, y, psi; ``inputs``: possibly none): ``y_pred`` the output
prediction C x(k|k-1), ``innovation`` z - y_pred (angles wrapped), ``innovation_cov`` its
(n, c, c) covariance, ``u`` the inputs (omit it for a filter without any), ``z`` the
measurement, ``track_age`` the cycles each ship has been tracked, and ``measured`` which ships
a report updated this cycle (default all; a predict-only ship has innovation 0 and z = y_pred).

The service may be slower than a replay: :meth:`Reporter.wait_for_service` waits for its
liveliness token, and :meth:`Reporter.publish` paces itself on the service's ingest queue
(``fdi/services/*/ingest``), waiting while it is more than half full instead of overflowing
it. ``clients/examples/filterpy_cell.py`` (a ship filter), ``filterpy_cv.py`` and
``stonesoup_cv.py`` (CV trackers on recorded AIS traffic) use it.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from fdi_service.schema import (
    DecodeError,
    EstimateArrays,
    FilterDescriptor,
    check_slice_count,
    decode_estimates,
    descriptor_key,
    encode_estimates,
    estimates_key,
    new_source_id,
    split_slices,
)


def _now() -> float:
    return time.monotonic()


#: the source id of this process's reporters: one publisher, whatever its filters
PROCESS_SOURCE = new_source_id()


class ReportError(ValueError):
    """A descriptor or batch the service would reject; ``reason`` is its drop reason."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class Reporter:
    """One local filter's publications.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the caller owns it).
    descriptor : FilterDescriptor or dict
        What the service needs to know of the filter (cell, spread, model, noise).
    descriptor_every : int
        Re-announce the descriptor every this many batches (a service that starts later
        also asks for it by a query) [batches].
    pace_interval : float
        Ask the service's ingest queue at most this often (0: never) [s].
    source : int, optional
        The source id every batch carries (default: this process's, one for all its
        reporters). The service takes a filter's batches from one source only; another
        source publishing the same filter is dropped and reported as a second source, and
        takes the filter over only once the first has been silent for a while (a restart).
    slices : int
        Cut every batch in this many slices of ships (schema version 4,
        ``fdi_service.schema.split_slices``), each on its own key
        (``.../estimates/{slices}/{s}``), so that shard K of a service sharded ``slices``
        ways (``fdi-service --shard K/N``, N = slices) receives slice K only (default 1:
        whole batches).
    """

    def __init__(
        self,
        session: Any,
        descriptor: FilterDescriptor | dict[str, Any],
        *,
        descriptor_every: int = 200,
        pace_interval: float = 0.5,
        source: int | None = None,
        slices: int = 1,
    ) -> None:
        self.slices = check_slice_count(slices)
        try:
            self.descriptor = FilterDescriptor.model_validate(
                descriptor.model_dump() if isinstance(descriptor, FilterDescriptor) else descriptor
            )
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(map(str, first["loc"]))
            raise ReportError("bad_descriptor", f"{where}: {first['msg']}") from None
        self.session = session
        self.descriptor_every = descriptor_every
        self.pace_interval = pace_interval
        self.source = PROCESS_SOURCE if source is None else source
        self._paced_at = time.monotonic()
        self.sent = 0
        #: seconds spent waiting for the service's queue to drain
        self.paused = 0.0
        self._body = self.descriptor.model_dump_json()
        self._pubs: list[Any] = []  # one per slice
        self._queryable: Any = None

    @property
    def fleet(self) -> str:
        return self.descriptor.fleet

    @property
    def filter_id(self) -> int:
        return self.descriptor.filter_id

    def __enter__(self) -> Reporter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        import zenoh

        key = descriptor_key(self.fleet, self.filter_id)
        self._pubs = [
            self.session.declare_publisher(
                estimates_key(self.fleet, self.filter_id, k, self.slices),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for k in range(self.slices)
        ]
        self._queryable = self.session.declare_queryable(key, self._on_query)
        self.announce()

    def close(self) -> None:
        for e in [*self._pubs, self._queryable]:
            if e is not None:
                e.undeclare()
        self._pubs, self._queryable = [], None

    def announce(self) -> None:
        """Put the descriptor (the service also gets it by querying)."""
        import zenoh

        key = descriptor_key(self.fleet, self.filter_id)
        self.session.put(key, self._body, congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_query(self, query: Any) -> None:
        query.reply(descriptor_key(self.fleet, self.filter_id), self._body)

    def wait_for_service(self, timeout: float = 30.0) -> bool:
        """Wait until a fleet-fdi service is up (its liveliness token) [s]; whether one is."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = list(self.session.liveliness().get("fdi/services/*", timeout=1.0))
            if any(r.ok is not None for r in replies):
                return True
            time.sleep(0.2)
        return False

    def queue_fill(self) -> float | None:
        """The fullest service ingest queue's fill, 0-1 (None: no service answered)."""
        fills = []
        for r in self.session.get("fdi/services/*/ingest", timeout=0.5):
            if r.ok is None:
                continue
            try:
                body = json.loads(r.ok.payload.to_bytes())
                fills.append(body["queue_depth"] / max(body["queue_capacity"], 1))
            except (ValueError, KeyError, TypeError):
                continue
        return max(fills) if fills else None

    def pace(self, high: float = 0.5, low: float = 0.25, max_wait: float = 60.0) -> None:
        """While the service's queue is fuller than ``high``, wait until it is below ``low``
        (at most ``max_wait`` [s])."""
        fill = self.queue_fill()
        if fill is None or fill <= high:
            return
        t0 = time.monotonic()
        while fill is not None and fill > low and time.monotonic() - t0 < max_wait:
            time.sleep(0.05)
            fill = self.queue_fill()
        self.paused += time.monotonic() - t0

    def batch(
        self,
        step: int,
        time: float,
        ship_ids: npt.ArrayLike,
        track_age: npt.ArrayLike,
        y_pred: npt.ArrayLike,
        innovation: npt.ArrayLike,
        innovation_cov: npt.ArrayLike,
        u: npt.ArrayLike | None = None,
        z: npt.ArrayLike | None = None,
        measured: npt.ArrayLike | None = None,
    ) -> bytes:
        """The encoded batch, checked as the service checks it (ReportError if not)."""
        c = len(self.descriptor.output_channels)
        q = len(self.descriptor.input_channels)
        ids = np.asarray(ship_ids, np.int64).reshape(-1)
        try:
            y = np.asarray(y_pred, float).reshape(-1, c)
            e = np.asarray(innovation, float).reshape(-1, c)
            arrays = EstimateArrays(
                fleet=self.fleet,
                filter_id=self.filter_id,
                step=int(step),
                time=float(time),
                ship_ids=ids,
                track_age=np.asarray(track_age, np.int64).reshape(-1),
                y_pred=y,
                innovation=e,
                innovation_cov=np.asarray(innovation_cov, float).reshape(-1, c, c),
                u=np.zeros((ids.size, 0)) if u is None else np.asarray(u, float).reshape(-1, q),
                z=y + e if z is None else np.asarray(z, float).reshape(-1, c),
                measured=None if measured is None else np.asarray(measured, bool).reshape(-1),
            )
        except ValueError as exc:
            raise ReportError(
                "bad_shape", f"{exc} (the descriptor declares {c} outputs and {q} inputs)"
            ) from None
        if u is None and q:
            raise ReportError("bad_shape", f"the descriptor declares {q} inputs; u is missing")
        n = arrays.ship_ids.size
        if arrays.measured is not None and arrays.measured.size != n:
            raise ReportError("bad_shape", f"measured has {arrays.measured.size} rows, ids {n}")
        for name in ("track_age", "y_pred", "innovation", "innovation_cov", "u", "z"):
            if getattr(arrays, name).shape[0] != n:
                rows = getattr(arrays, name).shape[0]
                raise ReportError("bad_shape", f"{name} has {rows} rows, ship_ids {n}")
        payload = encode_estimates(arrays, self.source)
        try:
            decode_estimates(payload)
        except DecodeError as exc:
            raise ReportError(exc.reason, str(exc)) from None
        return payload

    def publish(
        self, step: int, time: float, *arrays: npt.ArrayLike, **named: npt.ArrayLike
    ) -> None:
        """Check and send one step's batch (arguments as :meth:`batch`)."""
        if not self._pubs:
            raise RuntimeError("Reporter not started (use it as a context manager)")
        payload = self.batch(step, time, *arrays, **named)
        now = _now()
        if self.pace_interval and now - self._paced_at >= self.pace_interval:
            self._paced_at = now
            self.pace()
        if self.slices == 1:
            self._pubs[0].put(payload)
        else:  # every slice, empty ones too: the service knows the step's slices complete
            for part in split_slices(decode_estimates(payload), self.slices):
                self._pubs[part.slice_index].put(encode_estimates(part, self.source))
        self.sent += 1
        if self.sent % self.descriptor_every == 0:
            self.announce()
