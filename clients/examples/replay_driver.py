"""Run your own tracker per (cell, ship) on recorded AIS traffic and publish it to fleet-fdi.

The examples :mod:`clients.examples.filterpy_cv` (FilterPy) and
:mod:`clients.examples.stonesoup_cv` (Stone Soup) plug a tracker into :func:`cell_batches`:
the replay (:mod:`vessel_sim.replay`) reads and cleans the file, lays the grid and says each
cycle which ship reported and which cells see it; the tracker does the rest, as the
replay's built-in CV tracker would — a track starts on a report, predicts only in a cycle
without one, ends when its ship leaves the cell or falls silent. :func:`publish` sends the
batches through :class:`clients.reporter.Reporter` with no input and no heading, waiting
for the service and pacing on its queue.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from fdi_service.schema import EstimateArrays
from fdi_service.zenoh_config import DEFAULT_ENDPOINT, zenoh_config
from vessel_sim.ais import clean, read_reports
from vessel_sim.replay import Replay, ReplayConfig, sample_path

from ..reporter import Reporter

__all__ = ["Tracker", "cell_batches", "main", "publish"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]


class Tracker(Protocol):
    """One cell's tracks, one per ship, keyed by the ship's index in the replay."""

    def start(self, ship: int, z: Array, speed: float, course: float) -> None:
        """A new track on report z (2,) [m] with the reported speed [m/s] and course [rad]."""

    def cycle(self, ship: int, z: Array | None) -> tuple[Array, Array, Array]:
        """This cycle's output prediction (2,), innovation (2,) and its covariance (2, 2),
        after which the track is updated with z (None: predict only) and predicted to the
        next cycle."""

    def stop(self, ship: int) -> None:
        """The ship left the cell or fell silent."""


def cell_batches(replay: Replay, trackers: list[Tracker]) -> Iterator[list[EstimateArrays]]:
    """Each cycle's batches, one per cell, from ``trackers`` (one per cell)."""
    nl, n = replay.n_filters, replay.ids.size
    active = np.zeros((nl, n), bool)
    age = np.zeros((nl, n), np.int64)
    while not replay.done:
        rep = replay.next_reports()
        out = []
        for l, trk in enumerate(trackers):
            ended = np.nonzero(active[l] & ~rep.inside[l])[0]
            for s in ended:
                trk.stop(int(s))
            active[l] &= rep.inside[l]
            cont = np.nonzero(active[l])[0]
            y = np.zeros((cont.size, 2))
            e = np.zeros((cont.size, 2))
            cov = np.zeros((cont.size, 2, 2))
            for i, s in enumerate(cont):
                z = rep.z[l, s] if rep.measured[l, s] else None
                y[i], e[i], cov[i] = trk.cycle(int(s), z)
            age[l, cont] += 1
            meas = rep.measured[l, cont]
            out.append(
                EstimateArrays(
                    fleet=replay.cfg.fleet,
                    filter_id=l,
                    step=rep.k,
                    time=rep.t,
                    ship_ids=replay.ids[cont].astype(np.int64),
                    track_age=age[l, cont].copy(),
                    y_pred=y,
                    innovation=e,
                    innovation_cov=cov,
                    u=np.zeros((cont.size, 0)),
                    z=y + e,
                    measured=meas.copy(),
                )
            )
            new = np.nonzero(~active[l] & rep.inside[l] & rep.measured[l])[0]
            for s in new:
                trk.start(int(s), rep.z[l, s], float(rep.sog[s]), float(rep.cog[s]))
            active[l, new] = True
            age[l, new] = 0
        yield out


def publish(
    session: Any,
    replay: Replay,
    trackers: list[Tracker],
    wait: float = 30.0,
    cycles: int | None = None,
) -> int:
    """Announce the cells' descriptors and publish every cycle (or the first ``cycles``);
    returns the cycles sent."""
    reporters = [Reporter(session, d) for d in replay.descriptors()]
    for r in reporters:
        r.start()
    try:
        if not reporters[0].wait_for_service(wait):
            log.warning("no fleet-fdi service answered within %.0f s; publishing anyway", wait)
        sent = 0
        for batches in cell_batches(replay, trackers):
            for rep, b in zip(reporters, batches, strict=True):
                rep.publish(
                    b.step,
                    b.time,
                    b.ship_ids,
                    b.track_age,
                    b.y_pred,
                    b.innovation,
                    b.innovation_cov,
                    measured=b.measured_mask,
                )
            sent += 1
            if cycles is not None and sent >= cycles:
                break
            if sent % 100 == 0:
                log.info("cycle %d of %d", sent, replay.n_steps)
        return sent
    finally:
        for r in reporters:
            r.close()


def main(
    argv: Sequence[str] | None, doc: str, trackers: Callable[[Replay], Sequence[Tracker]]
) -> int:
    """The examples' command line: replay a file (default: the packaged Solent sample)
    through ``trackers(replay)`` and publish it."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("file", nargs="?", default=None, help="AIS file (default: the Solent sample)")
    p.add_argument("--fleet", default="replay")
    p.add_argument("--cycle", type=float, default=10.0, help="tracker cycle [s]")
    p.add_argument("--radar-noise", type=float, default=None, metavar="SIGMA")
    p.add_argument("--cycles", type=int, default=None, help="stop after this many cycles")
    p.add_argument("--zenoh-connect", default=DEFAULT_ENDPOINT)
    a = p.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s %(name)s: %(message)s")
    reports = clean(read_reports(a.file or sample_path()))
    replay = Replay(reports, ReplayConfig(fleet=a.fleet, cycle=a.cycle, radar_noise=a.radar_noise))
    import zenoh

    with zenoh.open(zenoh_config(connect=[a.zenoh_connect])) as session:
        n = publish(session, replay, list(trackers(replay)), cycles=a.cycles)
    log.info("published %d cycles", n)
    return 0
