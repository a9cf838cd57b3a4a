"""The simulator on the core: the controller protocol, compiled rollouts, :func:`simulate`
-> Trajectory, imperfections and per-trial metrics.
"""
