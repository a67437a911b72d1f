"""Past one process: shards by ship, an aggregator of their partial sums, a hot standby.

Every test statistic of :mod:`fdi_service.monitor` is a sum over samples within tracks (the
running sums of :class:`~fdi_service.monitor.sums.WindowSums`), so the sums of disjoint ship
sets add. A **shard** (``fdi-service --shard K/N``) takes the ships whose stable hash falls
on it (:mod:`.shards`), keeps their running sums per block of ``--partial-steps`` steps and
publishes each block's sums (:mod:`.partials`). An **aggregator** (``fdi-service
--aggregate --shards N``) calibrates once on every ship during the reference period,
hands the calibration to the shards (signed, :mod:`.signed`), then joins the shards' blocks
(:mod:`.joiner`) into windows and runs the tests, the decision, the store and the API. Two
aggregators on the same partials are a hot standby: the active one is chosen from their
liveliness tokens (:mod:`.election`) and alone publishes.

Pure code (arrays and bytes in, results out); the Zenoh side is :mod:`fdi_service.bus`.
"""
