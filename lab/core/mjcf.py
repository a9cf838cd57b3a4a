"""The lab's chains as MuJoCo models: :class:`~lab.core.params.ChainParams` on a box foot.

One source of truth: the links' masses, centre-of-mass positions and inertias come from
the same :class:`ChainParams` the CasADi builders use, and the joints are the lab's
(:mod:`lab.core.models`): hinges about +y, in chain order, ``q[i]`` of link ``i``
relative to link ``i - 1``, positive when the link's top moves toward +x.  The foot is a
box body under the ankle: heel and toe the failure criteria's ``foot_m``, the sole
``ankle_height_m`` below the ankle, with the :class:`~lab.core.contact.Contact`'s mass,
width, friction and softness (``solref = (timeconst_s, dampratio)``).  The foot moves in
the sagittal plane on three joints, ``foot_x`` and ``foot_z`` (slides) and
``foot_pitch`` (a hinge about y at the ankle); with ``welded=True`` it is fixed to the
world instead and nothing touches the ground.  The floor sits at ``z = -ankle_height_m``
so the ankle starts at the origin, as in the lab's models.  Built with ``MjSpec``;
:func:`mjcf_xml` writes it out for MuJoCo's own viewer.
"""

from __future__ import annotations

import mujoco

from lab.core.contact import Contact
from lab.core.params import ChainParams, check_foot

FOOT_JOINTS = ("foot_x", "foot_z", "foot_pitch")  # the free foot's planar joints, in order

# Collision bits: the floor (conaffinity 1|2) meets the sole (contype 1) and the links
# (contype 2); neither the links nor the sole meet each other.
_SOLE_BIT, _LINK_BIT = 1, 2


def link_body(i: int) -> str:
    """The MuJoCo body (and joint ``q<i>``) of the chain's link ``i``."""
    return f"link{i}"


def build_spec(
    params: ChainParams,
    contact: Contact | None = None,
    foot_m=(-0.1, 0.1),
    *,
    welded: bool = False,
    dt: float | None = None,
) -> mujoco.MjSpec:
    """The ``MjSpec`` of ``params`` standing on the foot ``contact`` spanning ``foot_m``
    (heel, toe) [m] about the ankle; ``dt`` [s] sets the model's time step."""
    contact = Contact() if contact is None else contact
    heel, toe = check_foot("foot_m", foot_m)
    if not isinstance(welded, bool):
        raise ValueError(f"welded = {welded!r} is not allowed: it must be true or false")
    h = contact.ankle_height_m
    spec = mujoco.MjSpec()
    spec.modelname = params.name.replace("/", "_")
    spec.option.gravity = [0.0, 0.0, -params.g_mps2]
    if dt is not None:
        spec.option.timestep = float(dt)
    solref = [contact.timeconst_s, contact.dampratio]
    friction = [contact.friction, 0.0, 0.0]  # condim 3: sliding friction only

    floor = spec.worldbody.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [5.0, 5.0, 0.1]
    floor.pos = [0.0, 0.0, -h]
    floor.contype, floor.conaffinity = 0, _SOLE_BIT | _LINK_BIT
    floor.condim = 3
    floor.friction = friction
    floor.solref = solref

    foot = spec.worldbody.add_body()
    foot.name = "foot"
    if not welded:
        for name, kind, axis in zip(
            FOOT_JOINTS,
            (mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE),
            ([1, 0, 0], [0, 0, 1], [0, 1, 0]),
        ):
            j = foot.add_joint()
            j.name, j.type, j.axis = name, kind, axis
    sole = foot.add_geom()
    sole.name = "sole"
    sole.type = mujoco.mjtGeom.mjGEOM_BOX
    sole.size = [(toe - heel) / 2, contact.foot_width_m / 2, h / 2]
    sole.pos = [(toe + heel) / 2, 0.0, -h / 2]
    sole.mass = contact.foot_mass_kg
    sole.contype, sole.conaffinity = (0, 0) if welded else (_SOLE_BIT, 0)
    sole.condim = 3
    sole.friction = friction
    sole.solref = solref
    sole.rgba = [0.3, 0.3, 0.35, 1.0]

    parent = foot
    for i, link in enumerate(params.links):
        body = parent.add_body()
        body.name = link_body(i)
        body.pos = [0.0, 0.0, 0.0 if i == 0 else params.links[i - 1].length_m]
        body.explicitinertial = True
        body.mass = link.mass_kg
        body.ipos = [0.0, 0.0, link.com_frac * link.length_m]
        # planar chain: only the inertia about y acts; the others keep MuJoCo's
        # triangle inequality and a positive-definite body
        body.inertia = [link.inertia, link.inertia, max(link.inertia, 1e-9)]
        joint = body.add_joint()
        joint.name = f"q{i}"
        joint.type = mujoco.mjtJoint.mjJNT_HINGE
        joint.axis = [0.0, 1.0, 0.0]
        geom = body.add_geom()
        geom.name = f"{link_body(i)}_geom"
        geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        geom.fromto = [0.0, 0.0, 0.0, 0.0, 0.0, link.length_m]
        geom.size = [min(0.25 * h, 0.02), 0.0, 0.0]  # thin: its bottom stays off the floor
        geom.mass = 0.0
        geom.contype, geom.conaffinity = (0, 0) if welded else (_LINK_BIT, 0)
        geom.rgba = [0.8, 0.5, 0.2, 1.0]
        parent = body
    return spec


def mjcf_xml(params: ChainParams, contact: Contact | None = None, foot_m=(-0.1, 0.1), **kw) -> str:
    """The MJCF text of :func:`build_spec` (opens in ``python -m mujoco.viewer``)."""
    spec = build_spec(params, contact, foot_m, **kw)
    spec.compile()
    return spec.to_xml()

