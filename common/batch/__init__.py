"""The in-process core over a batch: B independent runs (seeds x grid points x architectures) as one numpy
computation, bit-identical to running each alone (:func:`twinsync.experiment.run_experiment`).

Every state of the scalar core becomes an array of shape (B,), and every step is the scalar step's expression
evaluated elementwise in the same order (IEEE arithmetic is then the same number by number; the model algebra is
written out in :mod:`twinsync.twins.linear2`, shared with the scalar twins, so no BLAS kernel rounds differently).
Random draws stay per run: each run's generators are the scalar run's (``rng_for(seed, ...)``), drawn up front.

* :mod:`~twinsync.batch.plant` -- B local loops (plant + PID), one per seed.
* :mod:`~twinsync.batch.link` -- each run's uplink fates, drawn by the scalar :class:`~twinsync.netem.NetemLink`
  on the run's own generator (cheap: ~5 us a packet), as a delivery schedule.
* :mod:`~twinsync.batch.twins` -- architectures I, II, II-nowcast, III, III+ over B runs.
* :mod:`~twinsync.batch.health` -- the sync monitor over B runs.
* :mod:`~twinsync.batch.montecarlo` -- the runs of a list of (configuration, architecture): grouped, vectorised
  where the batch core covers them, the scalar core per run where it does not; scored per run by
  :func:`twinsync.experiment.score`.
"""
