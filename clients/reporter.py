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

Arrays per ship (n rows, SI units, angles in rad): ``y_pred`` the output prediction
C x(k|k-1) (x, y, psi), ``innovation`` z - y_pred (heading wrapped), ``innovation_cov`` its
(n, 3, 3) covariance, ``u`` the earth-frame input R(psi) tau [N, N, N m], ``z`` the measurement,
``track_age`` the steps each ship has been tracked. ``clients/examples/filterpy_cell.py``
wraps a FilterPy ``KalmanFilter`` this way.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from fdi_service.schema import (
    DecodeError,
    EstimateArrays,
    FilterDescriptor,
    decode_estimates,
    descriptor_key,
    encode_estimates,
    estimates_key,
)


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
    """

    def __init__(
        self,
        session: Any,
        descriptor: FilterDescriptor | dict[str, Any],
        *,
        descriptor_every: int = 200,
    ) -> None:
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
        self.sent = 0
        self._body = self.descriptor.model_dump_json()
        self._pub: Any = None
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
        self._pub = self.session.declare_publisher(
            estimates_key(self.fleet, self.filter_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._queryable = self.session.declare_queryable(key, self._on_query)
        self.announce()

    def close(self) -> None:
        for e in (self._pub, self._queryable):
            if e is not None:
                e.undeclare()
        self._pub = self._queryable = None

    def announce(self) -> None:
        """Put the descriptor (the service also gets it by querying)."""
        import zenoh

        key = descriptor_key(self.fleet, self.filter_id)
        self.session.put(key, self._body, congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_query(self, query: Any) -> None:
        query.reply(descriptor_key(self.fleet, self.filter_id), self._body)

    def batch(
        self,
        step: int,
        time: float,
        ship_ids: npt.ArrayLike,
        track_age: npt.ArrayLike,
        y_pred: npt.ArrayLike,
        innovation: npt.ArrayLike,
        innovation_cov: npt.ArrayLike,
        u: npt.ArrayLike,
        z: npt.ArrayLike,
    ) -> bytes:
        """The encoded batch, checked as the service checks it (ReportError if not)."""
        try:
            arrays = EstimateArrays(
                fleet=self.fleet,
                filter_id=self.filter_id,
                step=int(step),
                time=float(time),
                ship_ids=np.asarray(ship_ids, np.int64).reshape(-1),
                track_age=np.asarray(track_age, np.int64).reshape(-1),
                y_pred=np.asarray(y_pred, float).reshape(-1, 3),
                innovation=np.asarray(innovation, float).reshape(-1, 3),
                innovation_cov=np.asarray(innovation_cov, float).reshape(-1, 3, 3),
                u=np.asarray(u, float).reshape(-1, 3),
                z=np.asarray(z, float).reshape(-1, 3),
            )
        except ValueError as exc:
            raise ReportError("bad_shape", str(exc)) from None
        n = arrays.ship_ids.size
        for name in ("track_age", "y_pred", "innovation", "innovation_cov", "u", "z"):
            if getattr(arrays, name).shape[0] != n:
                rows = getattr(arrays, name).shape[0]
                raise ReportError("bad_shape", f"{name} has {rows} rows, ship_ids {n}")
        payload = encode_estimates(arrays)
        try:
            decode_estimates(payload)
        except DecodeError as exc:
            raise ReportError(exc.reason, str(exc)) from None
        return payload

    def publish(
        self, step: int, time: float, *arrays: npt.ArrayLike, **named: npt.ArrayLike
    ) -> None:
        """Check and send one step's batch (arguments as :meth:`batch`)."""
        if self._pub is None:
            raise RuntimeError("Reporter not started (use it as a context manager)")
        self._pub.put(self.batch(step, time, *arrays, **named))
        self.sent += 1
        if self.sent % self.descriptor_every == 0:
            self.announce()
