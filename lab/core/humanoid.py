"""TALOS as a model of the lab: a full-body, torque-controlled humanoid in MuJoCo.

The robot is built from the installed ``example-robot-data`` package (nothing is
vendored): its ``talos_reduced_box.urdf`` is read, its ``package://`` paths mapped to the
package's share folder, and the result edited as a ``mujoco.MjSpec``: a free joint on
the base, a floor, collision only between the two box soles and the floor, joint
armature, a motor on every joint limited to the URDF's effort, the ``implicitfast``
integrator at 0.5 ms.  The rest state is a standing posture (knees bent 0.6 rad, hip
and ankle pitch -0.3 rad) with both soles flat on the floor.

Every number of the robot (mass, CM height, sole size, the CM's place over the soles,
the hip's torque limit) is computed from the compiled model.  :meth:`Humanoid.template`
fits the paper's double pendulum to it (Section V), see :func:`fit_template`.  An
``MjModel`` is never pickled: a :class:`Humanoid` pickles as its constructor's
arguments and rebuilds its model on arrival.  docs/humanoid.md has the numbers.
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from importlib.metadata import PackageNotFoundError, distribution

import numpy as np

from lab.core.params import ChainParams, check_range, double_pendulum_params

URDF = "talos_reduced_box.urdf"
TIMESTEP_S = 5e-4  # [s] MuJoCo step: the gripper and head joints need it (and armature)
ARMATURE_KGM2 = 0.01  # [kg m^2] reflected rotor inertia on every joint
FLOOR_FRICTION = 1.0  # Coulomb coefficient between sole and floor
# The standing posture [rad]: per leg hip, knee and ankle pitch; every other joint at 0.
REST_POSTURE = {
    "leg_left_3_joint": -0.3,
    "leg_left_4_joint": 0.6,
    "leg_left_5_joint": -0.3,
    "leg_right_3_joint": -0.3,
    "leg_right_4_joint": 0.6,
    "leg_right_5_joint": -0.3,
}
LEGS = ("leg_left_1_link", "leg_right_1_link")  # the roots of the two leg subtrees
FEET = ("leg_left_6_link", "leg_right_6_link")  # the bodies that carry the box soles
HIP_PITCH = ("leg_left_3_joint", "leg_right_3_joint")
TORSO = "torso_2_link"  # where a push lands (at its centre of mass)
PUSH_LINKS = {-1: TORSO}  # a disturbance's link -> the body it pushes (the top one)


def package_share() -> str:
    """The installed example-robot-data share folder, or a ``ValueError`` saying how to
    install it."""
    try:
        dist = distribution("example-robot-data")
    except PackageNotFoundError:
        raise ValueError(
            "model = 'talos' is not available: install example-robot-data (pip install "
            "example-robot-data, about 130 MB)"
        ) from None
    path = next(f for f in dist.files or () if f.name == URDF)
    full = str(dist.locate_file(path))
    return full.split("/robots/talos_data/")[0]


def urdf_text() -> str:
    """The URDF with its package paths resolved and MuJoCo's import options added."""
    share = package_share()
    with open(f"{share}/robots/talos_data/robots/{URDF}") as fh:
        text = fh.read().replace("package://example-robot-data/", share + "/")
    root = ET.fromstring(text)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(mj, "compiler", discardvisual="true", fusestatic="false", balanceinertia="true")
    return ET.tostring(root, encoding="unicode")


def effort_limits(text: str) -> dict[str, float]:
    """Joint name -> the URDF's effort limit [N m]."""
    out = {}
    for joint in ET.fromstring(text).iter("joint"):
        limit = joint.find("limit")
        if joint.get("type") in ("revolute", "continuous") and limit is not None:
            out[joint.get("name")] = float(limit.get("effort"))
    return out


def build_mjmodel(shapes: bool = False):
    """The compiled ``MjModel`` of :func:`build_spec`."""
    return build_spec(shapes).compile()


def build_spec(shapes: bool = False):
    """The robot's ``MjSpec`` (see the module docstring for what is edited).

    The import keeps only geoms with collision bits, so the simulated model has the two
    soles and the floor.  ``shapes=True`` keeps every link's collision box too, with a
    bit that matches nothing (``conaffinity = 2``): the same bodies, joints and masses,
    for drawing the robot (:mod:`lab.reports.robot_anim`)."""
    import mujoco

    text = urdf_text()
    effort = effort_limits(text)
    spec = mujoco.MjSpec.from_string(text)
    spec.option.timestep = TIMESTEP_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    base = spec.worldbody.first_body()
    base.add_freejoint(name="root")
    for geom in spec.geoms:
        sole = geom.type == mujoco.mjtGeom.mjGEOM_BOX and geom.parent.name in FEET
        geom.contype, geom.conaffinity = (1, 1) if sole else (0, 2 if shapes else 0)
        if sole:
            geom.friction[0] = FLOOR_FRICTION
            geom.condim = 3
    floor = spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], contype=1, conaffinity=1
    )
    if shapes:  # a 0.1 m checker floor, so a drawing shows how far the robot moves
        spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                         builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=64, height=64,
                         rgb1=[0.45, 0.45, 0.5], rgb2=[0.3, 0.3, 0.35])
        mat = spec.add_material(name="grid", texrepeat=[50, 50])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
        floor.material = "grid"
        spec.compiler.discardvisual = False  # keep the material (the URDF's visuals are gone)
        spec.worldbody.add_light(pos=[1.0, 3.0, 4.0], dir=[-0.2, -0.6, -0.8], diffuse=[0.6] * 3)
    for joint in spec.joints:
        if joint.type == mujoco.mjtJoint.mjJNT_HINGE:
            joint.armature = ARMATURE_KGM2
            spec.add_actuator(
                name=joint.name,
                target=joint.name,
                trntype=mujoco.mjtTrn.mjTRN_JOINT,
                ctrllimited=1,
                ctrlrange=[-effort[joint.name], effort[joint.name]],
            )
    return spec


@dataclass(frozen=True, eq=False)
class Humanoid:
    """TALOS standing on both feet, for the MuJoCo engine only.

    ``engines = ("mujoco",)``.  State ``x = [qpos; qvel]`` (``nq = 39`` with the free
    base's quaternion, ``nv = 38``); ``nu = 32`` joint torques, actuator ``i`` on joint
    ``i + 1`` (the free joint is joint 0), bounded by :attr:`effort_Nm`.
    """

    name: str = "talos"
    engines: tuple = ("mujoco",)
    # the controller through which any template controller of the registry drives the
    # robot (controllers.registry.make wraps a template's name in it)
    driven_by: str = "wholebody"

    def __reduce__(self):
        return (Humanoid, ())

    @functools.cached_property
    def mj(self):
        """The compiled ``MjModel`` (built on first use; never pickled)."""
        return build_mjmodel()

    @functools.cached_property
    def mj_shapes(self):
        """The same robot with every link's box kept, for drawing (never simulated)."""
        return build_mjmodel(shapes=True)

    @property
    def nq(self) -> int:
        return self.mj.nq

    @property
    def nv(self) -> int:
        return self.mj.nv

    @property
    def nu(self) -> int:
        return self.mj.nu

    @property
    def nx(self) -> int:
        return self.nq + self.nv

    @property
    def effort_Nm(self) -> np.ndarray:
        """(nu,) the URDF's effort limit of each joint [N m]."""
        return self.mj.actuator_ctrlrange[:, 1].copy()

    @property
    def actuated_dofs(self) -> np.ndarray:
        """(nu,) the velocity index of each actuator's joint."""
        return self.mj.jnt_dofadr[self.mj.actuator_trnid[:, 0]]

    def joint_id(self, name: str) -> int:
        return self.mj.joint(name).id

    def check_link(self, link) -> int:
        """The body id a disturbance at ``link`` pushes (at that body's centre of mass):
        ``-1``, the top link as on the lab's chains, is the torso; others are refused."""
        if isinstance(link, bool) or link not in PUSH_LINKS:
            raise ValueError(
                f"link = {link!r} is not allowed on model 'talos': choose "
                f"{', '.join(f'{k} ({v})' for k, v in PUSH_LINKS.items())}"
            )
        return self.mj.body(PUSH_LINKS[link]).id

    @functools.cached_property
    def rest_state(self) -> np.ndarray:
        """``[qpos; qvel]`` at rest: the standing posture, soles flat on the floor."""
        import mujoco

        m = self.mj
        d = mujoco.MjData(m)
        for name, angle in REST_POSTURE.items():
            d.qpos[m.jnt_qposadr[self.joint_id(name)]] = angle
        d.qpos[2] = 0.0
        mujoco.mj_kinematics(m, d)
        z = min(corners[:, 2].min() for corners in self._sole_corners(d))
        d.qpos[2] = -z
        return np.concatenate([d.qpos, np.zeros(m.nv)])

    def sole_geoms(self) -> tuple[int, int]:
        """The geom ids of the left and right box soles."""
        import mujoco

        m = self.mj
        ids = []
        for foot in FEET:
            b = m.body(foot).id
            ids.append(
                next(
                    g
                    for g in range(m.ngeom)
                    if m.geom_bodyid[g] == b and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
                )
            )
        return tuple(ids)

    def _sole_corners(self, d) -> list[np.ndarray]:
        """Per sole, the (4, 3) world positions of its bottom face's corners."""
        out = []
        for g in self.sole_geoms():
            sx, sy, sz = self.mj.geom_size[g]
            local = np.array([[sx, sy, -sz], [sx, -sy, -sz], [-sx, sy, -sz], [-sx, -sy, -sz]])
            out.append(d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T)
        return out

    def sole_corners_local(self, inset_m: float = 0.0) -> list[tuple[int, np.ndarray]]:
        """Per sole, (its foot body id, the (4, 3) corners of its bottom face in that
        body's frame), each corner moved ``inset_m`` towards the sole's centre."""
        m = self.mj
        out = []
        for g in self.sole_geoms():
            sx, sy, sz = m.geom_size[g]
            check_range("sole_inset_m", inset_m, 0.0, 0.5 * min(sx, sy))
            sx, sy = sx - inset_m, sy - inset_m
            local = np.array([[sx, sy, -sz], [sx, -sy, -sz], [-sx, sy, -sz], [-sx, -sy, -sz]])
            R = _quat_mat(m.geom_quat[g])
            out.append((int(m.geom_bodyid[g]), m.geom_pos[g] + local @ R.T))
        return out

    @functools.cached_property
    def numbers(self) -> dict:
        """Mass, CM, soles and limits at rest, computed from the compiled model."""
        import mujoco

        m = self.mj
        d = mujoco.MjData(m)
        d.qpos[:] = self.rest_state[: m.nq]
        mujoco.mj_forward(m, d)
        corners = np.vstack(self._sole_corners(d))
        com = d.subtree_com[0].copy()
        legs = [m.body(b).id for b in LEGS]
        sole = self.sole_geoms()[0]
        effort = {m.joint(m.actuator_trnid[i, 0]).name: self.effort_Nm[i] for i in range(m.nu)}
        return {
            "mass_kg": float(m.body_subtreemass[0]),
            "legs_mass_kg": float(sum(m.body_subtreemass[b] for b in legs)),
            "com_m": com,
            "com_height_m": float(com[2] - corners[:, 2].mean()),
            "sole_size_m": (2 * float(m.geom_size[sole][0]), 2 * float(m.geom_size[sole][1])),
            "toe_m": float(corners[:, 0].max() - com[0]),
            "heel_m": float(corners[:, 0].min() - com[0]),
            "push_height_m": float(d.xipos[m.body(TORSO).id][2] - corners[:, 2].mean()),
            "hip_torque_limit_Nm": float(sum(effort[j] for j in HIP_PITCH)),
            "ankle_torque_limit_Nm": float(
                effort["leg_left_5_joint"] + effort["leg_right_5_joint"]
            ),
        }

    def lipm_ankle_bound_Ns(self, direction: int = 1) -> float:
        """:func:`lipm_ankle_bound` of this robot."""
        return lipm_ankle_bound(self, direction)

    @functools.cached_property
    def template_params(self) -> ChainParams:
        """The double pendulum fitted to the robot at rest (:func:`fit_template`)."""
        return fit_template(self)

    def template(self):
        """The fitted double pendulum as a lab model (the lab's engine runs it)."""
        from lab.core.models import build_model

        return build_model(self.template_params)

    @property
    def template_foot_m(self) -> tuple[float, float]:
        """The soles' heel and toe relative to the rest CM's ground point [m]."""
        return (self.numbers["heel_m"], self.numbers["toe_m"])


def lipm_ankle_bound(robot: Humanoid, direction: int = 1) -> float:
    """The linear inverted pendulum's ankle bound [N s] of ``robot`` at rest.

    ``m w d`` with ``w = sqrt(g / z_CM)`` and ``d`` the CM's horizontal distance to the
    toe (``direction = 1``, a forward push) or to the heel (``direction = -1``): the
    largest impulse after which the capture point ``x + v / w`` still lies on the sole.
    """
    if direction not in (1, -1) or isinstance(direction, bool):
        raise ValueError(f"direction = {direction!r} is not allowed: choose 1 or -1")
    n = robot.numbers
    d = n["toe_m"] if direction > 0 else -n["heel_m"]
    g = -float(robot.mj.opt.gravity[2])
    return n["mass_kg"] * math.sqrt(g / n["com_height_m"]) * d


def _quat_mat(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def group_inertia(m, d, bodies) -> tuple[float, np.ndarray, float]:
    """(mass, CM, sagittal inertia I_yy about that CM) of a set of bodies in ``d``."""
    mass = m.body_mass[bodies]
    pos = d.xipos[bodies]
    total = float(mass.sum())
    c = (mass[:, None] * pos).sum(axis=0) / total
    Iyy = 0.0
    for b, mb, p in zip(bodies, mass, pos, strict=True):
        R = d.ximat[b].reshape(3, 3)
        Iyy += (R @ np.diag(m.body_inertia[b]) @ R.T)[1, 1]
        Iyy += mb * ((p[0] - c[0]) ** 2 + (p[2] - c[2]) ** 2)
    return total, c, float(Iyy)


def fit_template(robot: Humanoid) -> ChainParams:
    """The paper's double pendulum fitted to ``robot`` at rest (Section V).

    Link 1 is the legs (both leg subtrees, feet included), link 2 the rest; the ankle
    is the rest CM's ground point.  ``L1`` is the hip pitch joints' height above the
    soles, ``c1 L1`` the legs' CM height; ``L2 = 2 (z_2 - L1)`` with ``c2 = 1/2`` puts
    the upper link's CM at the upper body's CM height ``z_2``.  ``I1, I2`` are the
    groups' sagittal inertias about their own CMs.  So the template's mass is the
    robot's and its CM height ``(m1 z_1 + m2 z_2) / m`` is the robot's exactly.
    ``meta["foot_m"]`` (the soles' heel and toe from the ankle) is the controllers'
    ``foot_m``; ``meta["hip_torque_limit_Nm"]`` (the two hip pitch joints' effort
    limits summed) their ``torque_limit_Nm``; ``meta["push_at"]`` the fraction of the
    upper link at the height of the torso's CM, where the robot is pushed.
    """
    import mujoco

    m = robot.mj
    d = mujoco.MjData(m)
    d.qpos[:] = robot.rest_state[: m.nq]
    mujoco.mj_forward(m, d)
    floor = d.subtree_com[0][2] - robot.numbers["com_height_m"]
    roots = [m.body(b).id for b in LEGS]
    legs = [b for b in range(1, m.nbody) if _ancestor(m, b, roots)]
    upper = [b for b in range(1, m.nbody) if b not in legs]
    m1, c_legs, I1 = group_inertia(m, d, legs)
    m2, c_up, I2 = group_inertia(m, d, upper)
    hip = np.mean([d.xanchor[robot.joint_id(j)][2] for j in HIP_PITCH]) - floor
    z1, z2 = c_legs[2] - floor, c_up[2] - floor
    params = double_pendulum_params(
        m1, m2, float(hip), float(2 * (z2 - hip)), c1=float(z1 / hip), c2=0.5, I1=I1, I2=I2,
        name="talos_template",
    )
    n = robot.numbers
    meta = {
        "fitted_to": robot.name,
        "foot_m": (n["heel_m"], n["toe_m"]),
        "hip_torque_limit_Nm": n["hip_torque_limit_Nm"],
        "ankle_torque_limit_Nm": n["ankle_torque_limit_Nm"],
        "push_at": float(min(1.0, max(0.0, (n["push_height_m"] - hip) / (2 * (z2 - hip))))),
    }
    return replace(params, meta=meta, g_mps2=-float(m.opt.gravity[2]))


def _ancestor(m, body: int, roots) -> bool:
    while body > 0:
        if body in roots:
            return True
        body = m.body_parentid[body]
    return False


@functools.cache
def talos() -> Humanoid:
    """The TALOS humanoid (one per process: its model takes 0.1-0.2 s to build)."""
    return Humanoid()
