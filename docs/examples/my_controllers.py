"""A controller variant kept in your own repository: a plug-in.

Importing this module registers ``lqr_cheap``: the lab's LQR (Eq. 2) with its torque
weights R scaled by ``r_scale``, so that it pushes harder.  A study names the module in
``[study] plugins``; the CLI takes ``--plugin my_controllers.py``; an installed package
declares it in the entry-point group ``balance_lab.controllers``.
"""

import controllers


@controllers.register("lqr_cheap")
def lqr_cheap(model, r_scale=0.1):
    """Eq. (2) with R = r_scale * 100 on every joint (the Fig. 4 weights scaled)."""
    if not r_scale > 0:
        raise ValueError(f"r_scale = {r_scale!r} is not allowed: it must be > 0")
    return controllers.make("lqr", model, R=[100.0 * r_scale] * model.nu)
