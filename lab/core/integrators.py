"""The fixed-step integrator shared by the simulator and the shooting transcription.

:func:`rk4` is the classical fourth-order Runge-Kutta step of ``x' = f(x)``::

    k1 = f(x), k2 = f(x + dt/2 k1), k3 = f(x + dt/2 k2), k4 = f(x + dt k3)
    x+ = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)

written once, for CasADi expressions and numpy arrays alike (the order of the
operations is part of the contract: the compiled rollouts and the controllers' models
of them agree bit for bit).
"""

from __future__ import annotations


def rk4(f, x, dt):
    """One RK4 step of length ``dt`` of ``x' = f(x)`` from ``x``."""
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
