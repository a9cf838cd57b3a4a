"""The simulator on the core: :func:`lab.simulate` -> :class:`~lab.sim.trajectory.Trajectory`
over interchangeable engines (:mod:`lab.sim.engines`; the lab's compiled RK4 in
:mod:`lab.sim.engines.lab`), the checked trial an engine receives (:mod:`lab.sim.trial`),
the engine-neutral sampled loop (:mod:`lab.sim.sampling`), compiled rollouts,
imperfections and per-trial metrics.  The controller protocol lives in
:mod:`controllers.base`, not here.
"""
