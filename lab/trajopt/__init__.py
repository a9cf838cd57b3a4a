"""Trajectory optimisation: the spline transcription shared by the recoverability bound
and the recovery planner (``transcription``, ``derivatives``, ``planner``) and the
multiple-shooting transcription of the real-time MPC with its QP (``shooting``,
``shooting_qp``).
"""
