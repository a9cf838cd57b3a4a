"""Trajectory optimisation shared by the recoverability bound and the planners: the spline
transcription (public names) and the recovery planner.
"""
