"""Any fixed-base serial hinge arm from MJCF as a control-affine system.

State ``x = (q, q')`` in R^{2 nq}, input the joint torques ``τ`` in R^{nq}:

    q'' = M(q)^{-1} (τ − C(q, q') q' − G(q)) + δ,

so ``f = [q'; −M^{-1}(C q' + G)]``, ``g = [0; M^{-1}]`` and ``D = [0; I_nq]``
(``δ = −M^{-1} τ_d`` is the acceleration-level disturbance). ``M`` includes
MuJoCo's armature. Dynamics come from :class:`~torchcbf.dynamics.RigidBodyDynamics`
on the compiled MJCF, the end-effector and any further points' kinematics from
the same pass. Passive joint forces (damping, stiffness, friction loss,
gravity compensation) are not part of ``f``: MuJoCo applies them, the model
here does not, and loading a model that has them warns (``ModelWarning``,
naming the joints; the in-repo arms set none).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import mujoco
import numpy as np
import torch

from torchcbf import _linalg
from torchcbf._validation import check_finite, check_last_dim
from torchcbf.dynamics.rigid_body import (
    LinkPoints,
    RigidBodyDynamics,
    SitePosition,
    SiteTerms,
    chain_from_model,
)
from torchcbf.errors import (
    ConfigurationError,
    ModelError,
    ModelWarning,
    ShapeError,
    warn_caller,
)
from torchcbf.fastpath.compiled import compile_fn
from torchcbf.fastpath.trace_memo import once
from torchcbf.systems.control_affine import ControlAffineSystem

if TYPE_CHECKING:
    import pytorch_kinematics as pk
    import pytorch_kinematics.transforms as pk_tf

__all__ = ["Manipulator", "PointSet", "SecondOrderTerms"]

# the in-repo UR5e, used by the examples (cheap to compile)
_UR5E_MJCF = Path(__file__).with_name("ur5e.xml")


class SecondOrderTerms(NamedTuple):
    """Everything the analytic barrier chain needs at ``x``, from one pass.

    Attributes:
        acc: `(..., nq)` drift acceleration ``−M^{-1}(C q' + G)``.
        B: `(..., nq, nq)` input gain ``M^{-1}``.
        ee: the end-effector site's :class:`~torchcbf.dynamics.rigid_body.SiteTerms`
            (``p`` `(..., 3)`, ``J`` `(..., nq, 3)`, ``v``, ``dv_dq``).
        mass_matrix: `(..., nq, nq)` ``M(q)``.
        bias: `(..., nq)` ``C(q, q') q' + G(q)``.
        points: the robot's ``K`` points' terms batched over the points (``p``
            `(..., K, 3)`, ``J`` `(..., K, nq, 3)`, ``v`` `(..., K, 3)`,
            ``dv_dq`` `(..., K, nq, 3)`), ``None`` when it has none.

    Example:
        >>> import torch
        >>> from torchcbf.robots import UR5e
        >>> arm = UR5e(points=["flange", ("forearm", (-0.2, 0.0, 0.0))])
        >>> t = arm.second_order_terms(torch.zeros(2, 12, dtype=torch.float64))
        >>> t.acc.shape, t.B.shape, t.ee.J.shape, t.points.J.shape
        (torch.Size([2, 6]), torch.Size([2, 6, 6]), torch.Size([2, 6, 3]), torch.Size([2, 2, 6, 3]))
    """

    acc: torch.Tensor
    B: torch.Tensor
    ee: SiteTerms
    mass_matrix: torch.Tensor
    bias: torch.Tensor
    points: SiteTerms | None = None


class PointSet(NamedTuple):
    """Named points on the links with a radius each, as
    :meth:`Manipulator.collision_points` and :meth:`Manipulator.link_points`
    place them; pass it as ``points=`` to keep names and radii.

    Attributes:
        names: one name per point.
        points: the specifications, ``(body name, (x, y, z))`` in that body's
            frame (what ``Manipulator(points=...)`` takes).
        radii: `(K,)` float64, the radius of the sphere each point stands for
            (0 where no geometry gave one).

    Example:
        >>> from torchcbf.robots import PointSet
        >>> import torch
        >>> pts = PointSet(("tip",), (("link7", (0.0, 0.0, 0.1)),), torch.tensor([0.05], dtype=torch.float64))
        >>> len(pts.names), pts.points[0][0], pts.radii.tolist()
        (1, 'link7', [0.05])
    """

    names: tuple[str, ...]
    points: tuple[tuple[str | int, tuple[float, float, float]], ...]
    radii: torch.Tensor


def load_mjcf(mjcf, arg: str = "mjcf") -> tuple[mujoco.MjModel, Path | None]:
    """``(model, resolved path or None)`` from an MJCF path or a compiled model.

    Raises:
        ModelError: the file is missing or does not compile; ``arg`` names the
            argument in the message.
    """
    if isinstance(mjcf, mujoco.MjModel):
        return mjcf, None
    if not isinstance(mjcf, (str, Path)):
        raise ModelError(
            f"expected `{arg}` to be a path or a mujoco.MjModel, got "
            f"{type(mjcf).__name__}"
        )
    path = Path(mjcf)
    if not path.is_file():
        raise ModelError(f"`{arg}` {str(path)!r} does not exist or is not a file")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:
        raise ModelError(f"could not compile `{arg}` {str(path)!r}: {e}") from e
    return model, path.resolve()


def build_kinematic_chain(path: Path, model: mujoco.MjModel) -> pk.Chain:
    """A float64 pytorch-kinematics chain of the MJCF at ``path``.

    ``build_chain_from_mjcf`` stores the frame offsets in float32 (an error of
    ~1e-8 m); they are replaced by the float64 numbers of the compiled model
    before the chain is rebuilt in float64.
    """
    # Imported here: pytorch-kinematics takes seconds to import and only the
    # reference chain needs it, not ``import torchcbf``.
    import pytorch_kinematics as pk
    import pytorch_kinematics.transforms as pk_tf

    try:
        chain = pk.build_chain_from_mjcf(path.read_text())
    except Exception as e:
        raise ModelError(
            f"pytorch_kinematics could not build a chain from `mjcf_path` {path} "
            f"(mujoco {mujoco.__version__}; pytorch-kinematics 0.10 needs "
            f"mujoco < 3.12): {type(e).__name__}: {e}"
        ) from e
    f64 = torch.float64
    bodies = {model.body(b).name: b for b in range(model.nbody)}
    sites = {model.site(s).name: s for s in range(model.nsite)}

    def offset(pos, quat) -> pk_tf.Transform3d:
        return pk_tf.Transform3d(
            pos=torch.as_tensor(np.array(pos), dtype=f64),
            rot=torch.as_tensor(np.array(quat), dtype=f64),
            dtype=f64,
        )

    def visit(frame) -> None:
        if frame.name in bodies:
            b = bodies[frame.name]
            frame.link.offset = offset(model.body_pos[b], model.body_quat[b])
            if frame.joint.joint_type != "fixed":
                j = int(model.body_jntadr[b])
                axis = torch.as_tensor(np.array(model.jnt_axis[j]), dtype=f64)
                frame.joint.axis = axis / axis.norm()
                frame.joint.offset = pk_tf.Transform3d(
                    pos=torch.as_tensor(np.array(model.jnt_pos[j]), dtype=f64),
                    dtype=f64,
                )
        elif frame.name in sites:
            s = sites[frame.name]
            frame.link.offset = offset(model.site_pos[s], model.site_quat[s])
        for child in frame.children:
            visit(child)

    root = chain.find_frame(model.body(0).name)
    visit(root)
    return pk.Chain(root, dtype=f64)


def _actuator_name(model: mujoco.MjModel, a: int) -> str:
    return model.actuator(a).name or f"<actuator {a}>"


def _warn_passive_forces(model: mujoco.MjModel) -> None:
    """Warn, naming the joints, when MuJoCo would apply passive joint forces
    (damping, stiffness, friction loss, gravity compensation, tendon springs,
    dampers, friction and armature, fluid drag) or constraints (equality,
    tendon limits) that ``f`` leaves out:
    the filter's model then differs from the simulated arm by them, and only
    a disturbance model (the GP) can account for them."""
    terms = {
        "damping": np.asarray(model.dof_damping),
        "stiffness": np.asarray(model.jnt_stiffness),
        "frictionloss": np.asarray(model.dof_frictionloss),
    }
    found = []
    for what, values in terms.items():
        joints = [model.joint(j).name or f"<joint {j}>" for j in np.flatnonzero(values)]
        if joints:
            found.append(f"{what} on {joints}")
    if np.any(np.asarray(model.body_gravcomp) != 0):
        found.append("gravity compensation (body gravcomp)")
    tendon_terms = {
        "tendon stiffness": model.tendon_stiffness,
        "tendon damping": model.tendon_damping,
        "tendon friction loss": model.tendon_frictionloss,
        # tendon armature adds to MuJoCo's mass matrix, which M leaves out
        "tendon armature (in MuJoCo's mass matrix)": getattr(
            model, "tendon_armature", np.zeros(model.ntendon)
        ),
        "tendon limits": model.tendon_limited,
    }
    for what, values in tendon_terms.items():
        if model.ntendon and np.any(np.asarray(values) != 0):
            found.append(what)
    if model.opt.density > 0 or model.opt.viscosity > 0:
        found.append("fluid forces (option density or viscosity)")
    if model.neq:
        found.append(f"{model.neq} equality constraint(s)")
    if found:
        warn_caller(
            "the model has passive joint forces or constraints that MuJoCo "
            "applies and the "
            f"Manipulator's dynamics f do not include: {'; '.join(found)}. The "
            "filter's model then differs from the simulated arm by them; set "
            "them to 0 in the MJCF, or let a disturbance model learn them",
            ModelWarning,
        )


def _check_actuators(model: mujoco.MjModel) -> None:
    """One plain torque motor per joint, actuator ``k`` on joint ``k``, or no
    actuators at all: the input ``u`` is then the joint torque vector, in
    joint order, as the dynamics ``g = [0; M⁻¹]`` and the MuJoCo loop
    (``ctrl = u``, which needs the motors) assume."""
    nu, nv = int(model.nu), int(model.nv)
    if nu == 0:  # no actuators at all: u is the joint torque vector itself
        return
    if nu != nv:
        raise ModelError(
            f"the model has {nu} actuators for {nv} joints; a Manipulator needs "
            "exactly one torque motor per joint"
        )
    joint_trn = int(mujoco.mjtTrn.mjTRN_JOINT)
    fixed = int(mujoco.mjtGain.mjGAIN_FIXED)
    no_bias = int(mujoco.mjtBias.mjBIAS_NONE)
    no_dyn = int(mujoco.mjtDyn.mjDYN_NONE)
    for a in range(nu):
        name = _actuator_name(model, a)
        if int(model.actuator_trntype[a]) != joint_trn:
            raise ModelError(f"actuator {name!r} does not drive a joint directly")
        j = int(model.actuator_trnid[a, 0])
        if j != a:
            raise ModelError(
                f"actuator {name!r} (number {a}) drives joint "
                f"{model.joint(j).name or j!r}; actuator k must drive joint k so "
                "that u follows the joint order"
            )
        motor = (
            int(model.actuator_gaintype[a]) == fixed
            and float(model.actuator_gainprm[a, 0]) == 1.0
            and int(model.actuator_biastype[a]) == no_bias
            and int(model.actuator_dyntype[a]) == no_dyn
        )
        gear = float(model.actuator_gear[a, 0])
        if motor and gear != 1.0:
            raise ModelError(
                f"actuator {name!r} has gear {gear:g}: u must be the joint torque "
                f'(ctrl = u), so write the motor with gear="1" and its ctrlrange '
                f"times {gear:g} (the same joint torques)"
            )
        if not motor:
            raise ModelError(
                f"actuator {name!r} is not a plain torque motor with gear 1 (a "
                "<motor> whose force is ctrl): u must be the joint torque"
            )


def model_torque_limits(model: mujoco.MjModel) -> np.ndarray:
    """Per-joint torque bound from the joint actuators' control ranges (times
    their gears), their force ranges and the joints' actuator force ranges: the
    smallest symmetric bound among those set; ``inf`` where none is."""
    limits = np.full(model.nv, np.inf)
    joint_trn = int(mujoco.mjtTrn.mjTRN_JOINT)
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) != joint_trn:
            continue
        dof = int(model.jnt_dofadr[int(model.actuator_trnid[a, 0])])
        if model.actuator_ctrllimited[a]:
            lo, hi = model.actuator_ctrlrange[a]
            bound = min(abs(lo), abs(hi)) * abs(model.actuator_gear[a, 0])
            limits[dof] = min(limits[dof], bound)
        if model.actuator_forcelimited[a]:
            lo, hi = model.actuator_forcerange[a]
            limits[dof] = min(limits[dof], abs(lo), abs(hi))
    # joint-side actuator force ranges (MuJoCo >= 3.0)
    joint_limited = getattr(model, "jnt_actfrclimited", np.zeros(model.njnt))
    for j in range(model.njnt):
        if joint_limited[j]:
            lo, hi = model.jnt_actfrcrange[j]
            dof = int(model.jnt_dofadr[j])
            limits[dof] = min(limits[dof], abs(lo), abs(hi))
    return limits


def _resolve_torque_limits(model: mujoco.MjModel, torque_limits) -> torch.Tensor:
    """The given limits, checked, or the model's; every joint must have one."""
    nv = int(model.nv)
    if torque_limits is None:
        limits = model_torque_limits(model)
        missing = [
            model.joint(j).name or str(j) for j in np.flatnonzero(~np.isfinite(limits))
        ]
        if missing and model.nu == 0:
            raise ModelError(
                "the model has no actuators and so no torque limits; give "
                f"`torque_limits=` (({nv},) positive)"
            )
        if missing:
            raise ModelError(
                f"no torque limit for joints {missing}: their actuators set no "
                "ctrlrange or forcerange; give `torque_limits=` ((nq,) positive)"
            )
        zero = [model.joint(j).name or str(j) for j in np.flatnonzero(limits <= 0)]
        if zero:
            # the symmetric box |u_i| <= limit pins such a joint's torque at 0
            raise ModelError(
                f"a zero torque limit for joints {zero}: a range with 0 at one end "
                '(e.g. ctrlrange="0 5") leaves no symmetric box around 0; give '
                "`torque_limits=` ((nq,) positive)"
            )
        return torch.as_tensor(limits, dtype=torch.float64)
    limits = torch.as_tensor(torque_limits, dtype=torch.float64).detach().clone()
    if tuple(limits.shape) != (nv,):
        raise ConfigurationError(
            f"expected `torque_limits` of shape ({nv},), got {tuple(limits.shape)}"
        )
    if not bool((torch.isfinite(limits) & (limits > 0)).all()):
        raise ConfigurationError(
            f"expected finite positive `torque_limits`, got {limits.tolist()}"
        )
    return limits


class Manipulator(ControlAffineSystem):
    """A fixed-base serial hinge arm from MJCF: `n = 2 nq` states, `s = nq`
    torques, `p = nq` disturbances.

    Args:
        mjcf: the MJCF file, or a compiled ``mujoco.MjModel`` (kept by reference:
            its numbers are read once, here).
        ee_site: name of the MJCF site used as the end effector.
        torque_limits: `(nq,)` positive bounds ``|τ_k| ≤ τ_max,k``; default the
            model's (its motors' ``ctrlrange`` times gear, ``forcerange``, the
            joints' ``actuatorfrcrange``: the smallest set). MuJoCo still clips
            at ``ctrlrange``.
        points: further points whose kinematics the shared pass gives in
            ``second_order_terms(x).points``: site names or ``(body name,
            (x, y, z))`` offsets in that body's frame, or a :class:`PointSet`
            (e.g. :meth:`collision_points`), whose names and radii are kept.
        validate_inputs: check shapes and finiteness of every tensor argument
            (turn off in hot loops once the inputs are known to be sound).

    Attributes:
        model: the compiled ``mujoco.MjModel``.
        mjcf_path: resolved :class:`~pathlib.Path` of the MJCF (``None`` when
            built from an ``MjModel``).
        nq: the number of joints.
        ee_site: the end-effector site name.
        rigid_body: the :class:`~torchcbf.dynamics.RigidBodyDynamics` module.
        torque_limits, q_min, q_max: `(nq,)` float64 buffers (``±inf`` where the
            MJCF sets no joint range).
        point_names, point_specs: the ``K`` points' names and specifications;
            ``point_radii``: `(K,)` buffer (0 unless a :class:`PointSet` gave them).

    Raises:
        ModelError: the file is missing or does not compile; a free, ball or
            slide joint; a kinematic tree; no joints; actuators that are not
            one plain torque motor per joint (actuator ``k`` on joint ``k``,
            gear 1; a model without actuators needs ``torque_limits``); a
            missing ``ee_site`` or point; no torque limit for some joint.
        ConfigurationError: ``torque_limits`` of the wrong shape or not
            positive.

    Example:
        >>> import torch
        >>> from torchcbf.robots import Manipulator
        >>> from torchcbf.robots.manipulator import _UR5E_MJCF  # the in-repo UR5e
        >>> arm = Manipulator(_UR5E_MJCF, ee_site="flange")
        >>> arm.nq, arm.state_dim, arm.torque_limits.tolist()
        (6, 12, [150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
        >>> q = torch.zeros(6, dtype=torch.float64)
        >>> arm.ee_position(q).round(decimals=4).tolist()  # UR's zero pose
        [-0.8172, -0.2329, 0.0628]
        >>> x = arm.state(q, torch.zeros(6, dtype=torch.float64))
        >>> arm.f(x).shape, arm.g(x).shape, arm.D(x).shape
        (torch.Size([12]), torch.Size([12, 6]), torch.Size([12, 6]))

        Points along the links from the collision capsules, in the same pass:

        >>> pts = arm.collision_points(per_link=3)  # 6 capsules, 3 points each
        >>> arm.set_points(pts).second_order_terms(x).points.J.shape  # (K, nq, 3)
        torch.Size([18, 6, 3])
        >>> pts.names[:2], pts.radii[:2].tolist()
        (('shoulder_col/0', 'shoulder_col/1'), [0.06, 0.06])
    """

    second_order = True  # f = [q'; a], g = [0; B], D = [0; I]: the chain's fast path
    _mjcf_arg = "mjcf"  # the argument the load errors name

    def _check_model(self, model: mujoco.MjModel, mjcf) -> None:
        """A preset's checks on the loaded model, before the general ones."""

    def __init__(
        self,
        mjcf: str | Path | mujoco.MjModel,
        *,
        ee_site: str,
        torque_limits: Sequence[float] | torch.Tensor | None = None,
        points: Sequence | PointSet | None = None,
        validate_inputs: bool = True,
    ) -> None:
        model, path = load_mjcf(mjcf, self._mjcf_arg)
        self._check_model(model, mjcf)
        nq = int(model.nv)
        super().__init__(2 * nq, nq, nq)
        self.nq = nq
        self.rigid_body = RigidBodyDynamics(model)  # refuses non-hinge joints, trees
        _check_actuators(model)
        _warn_passive_forces(model)
        site_names = [model.site(s).name for s in range(model.nsite)]
        if ee_site not in site_names:
            where = path.name if path is not None else "the given MjModel"
            raise ModelError(
                f"`ee_site` {ee_site!r} is not a site of {where}; available sites: "
                f"{site_names}"
            )
        self.model = model
        self.mjcf_path = path
        self.ee_site = ee_site
        self.validate_inputs = validate_inputs
        # the pytorch-kinematics reference chain, built on first use: it takes
        # seconds (importing pytorch-kinematics) and only the reference needs it
        self._pk_chain = None
        self._ee = SitePosition(model, ee_site)
        self._terms_cache: tuple | None = None
        self._compiled_terms = None

        f64 = torch.float64
        limited = np.asarray(model.jnt_limited, dtype=bool)
        rng = np.asarray(model.jnt_range, dtype=np.float64)
        self.register_buffer(
            "q_min", torch.as_tensor(np.where(limited, rng[:, 0], -np.inf), dtype=f64)
        )
        self.register_buffer(
            "q_max", torch.as_tensor(np.where(limited, rng[:, 1], np.inf), dtype=f64)
        )
        self.register_buffer(
            "torque_limits", _resolve_torque_limits(model, torque_limits)
        )
        D = torch.zeros(2 * nq, nq, dtype=f64)
        D[nq:] = torch.eye(nq, dtype=f64)
        self.register_buffer("_D", D)
        self.set_points(points)

    # ----------------------------------------------------------------- points
    def set_points(self, points: Sequence | PointSet | None) -> Manipulator:
        """Replace the points of the shared pass (``None`` or empty: none).

        Drops the cached pass and any compiled pass (call :meth:`compile`
        again). Returns ``self``.

        Raises:
            ModelError: an unknown site or body, a malformed point or one on a
                body welded to the world.
        """
        if isinstance(points, PointSet):
            specs, names = list(points.points), tuple(points.names)
            radii = torch.as_tensor(points.radii, dtype=torch.float64).reshape(-1)
            if len(names) != len(specs) or radii.numel() != len(specs):
                raise ConfigurationError(
                    f"`points`: {len(names)} names, {len(specs)} points and "
                    f"{radii.numel()} radii; expected one of each per point"
                )
        else:
            specs = [] if points is None else list(points)
            names, radii = None, torch.zeros(len(specs), dtype=torch.float64)
        self._points = LinkPoints(self.model, specs) if specs else None
        self.point_specs = tuple(specs)
        self.point_names = (
            names
            if names is not None
            else (self._points.names if self._points is not None else ())
        )
        self.register_buffer("point_radii", radii.to(device=self._D.device))
        if self._points is not None:
            self._points.to(device=self._D.device)
        self._terms_cache = None
        self._compiled_terms = None
        return self

    def link_points(self, per_link: int = 2) -> PointSet:
        """``per_link`` points on each link, evenly along the segment from its
        joint's origin to the next joint's (the last link: to the ``ee_site``),
        at the centres of ``per_link`` equal pieces; radius 0. Links whose
        segment has no length (two joints through one point) get none.

        Raises:
            ConfigurationError: ``per_link`` < 1.
        """
        _check_per_link(per_link)
        placed = self._segment_points(per_link)
        return PointSet(
            tuple(name for _, name, _ in placed),
            tuple(spec for _, _, spec in placed),
            torch.zeros(len(placed), dtype=torch.float64),
        )

    def collision_points(self, per_link: int = 3, group: int | None = None) -> PointSet:
        """Points covering the links' capsule, cylinder and sphere geoms (of
        geom ``group`` only, if given), with each geom's radius: ``per_link``
        points evenly along a capsule's or cylinder's segment, ends included
        (1: its centre), a sphere's centre. A link with none of these geoms
        gets :meth:`link_points` (radius 0; a zero-length link, its joint's
        anchor), with a ``ModelWarning`` naming it. Geoms welded to the world are skipped. Spheres of the geom radius
        at the points lie inside the capsule; between two points ``s`` apart
        they miss at most ``r − sqrt(r² − s²/4)`` of its surface.

        Raises:
            ConfigurationError: ``per_link`` < 1.
        """
        _check_per_link(per_link)
        model, data = self.model, chain_from_model(self.model)
        names, specs, radii = [], [], []
        covered = set()
        for g in range(model.ngeom):
            placed = _geom_points(model, g, per_link, group)
            body = int(model.geom_bodyid[g])
            if not placed or int(data["body_link"][body]) < 0:
                continue
            covered.add(int(data["body_link"][body]))
            label = model.geom(g).name or f"{self._body_label(body)}:geom{g}"
            for i, (offset, r) in enumerate(placed):
                names.append(f"{label}/{i}")
                specs.append((self._body_label(body), offset))
                radii.append(r)
        bare = set(range(self.nq)) - covered
        for k, name, spec in self._segment_points(per_link):
            if k in bare:  # no geometry: points between the joints
                names.append(name)
                specs.append(spec)
                radii.append(0.0)
        for k in sorted(bare - {k for k, _, _ in self._segment_points(1)}):
            # the next joint sits at this one's anchor: the link is that point
            names.append(f"link{k}/0")
            anchor = tuple(float(v) for v in data["anchor"][k])
            specs.append((self._body_label(int(data["joint_body"][k])), anchor))
            radii.append(0.0)
        if bare:
            links = [self._body_label(int(data["joint_body"][k])) for k in sorted(bare)]
            warn_caller(
                f"links {links} have no capsule, cylinder or sphere geom"
                f"{'' if group is None else f' in group {group}'}: their points lie "
                "between the joints with radius 0, so a barrier keeps only that "
                "line, not the link's volume, clear; give them points and radii "
                "(a PointSet) for their real size",
                ModelWarning,
            )
        radii = torch.tensor(radii, dtype=torch.float64)
        return PointSet(tuple(names), tuple(specs), radii)

    def _segment_points(self, per_link: int) -> list[tuple[int, str, tuple]]:
        """``(link, name, spec)`` of :meth:`link_points`."""
        data = chain_from_model(self.model)
        t = (np.arange(per_link) + 0.5) / per_link
        out = []
        for k, (a, b) in enumerate(self._link_segments(data)):
            if np.linalg.norm(b - a) < 1e-9:
                continue
            body = self._body_label(int(data["joint_body"][k]))
            for i, ti in enumerate(t):
                offset = tuple(float(x) for x in a + ti * (b - a))
                out.append((k, f"link{k}/{i}", (body, offset)))
        return out

    def _body_label(self, body: int) -> str | int:
        """A body's name, or its id where it has none (both resolve as points)."""
        return self.model.body(body).name or body

    def _link_segments(self, data: dict) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per link, in its frame: its joint's anchor and the next joint's (the
        last link: the ee site's position when it is on that link)."""
        nq, anchor = self.nq, data["anchor"]
        out = []
        for k in range(nq):
            if k + 1 < nq:
                end = data["fixed_R"][k + 1] @ anchor[k + 1] + data["fixed_p"][k + 1]
            elif self._ee.link == k:
                end = self._ee.offset.detach().cpu().numpy()
            else:
                end = anchor[k]
            out.append((anchor[k], end))
        return out

    def point_positions(self, q: torch.Tensor) -> torch.Tensor:
        """World positions of the points: `(..., nq)` -> `(..., K, 3)`
        (differentiable; the pass gives the same with the Jacobians)."""
        self._check(q, self.nq, "q")
        if self._points is None:
            return q.new_zeros(*q.shape[:-1], 0, 3)
        R, p = self.rigid_body.forward_kinematics(q)
        links = self._points.links.to(q.device)
        off = self._points.offsets.to(dtype=q.dtype, device=q.device)
        Rk, pk_ = R.index_select(-3, links), p.index_select(-2, links)
        return pk_ + (Rk @ off.unsqueeze(-1)).squeeze(-1)

    # ----------------------------------------------------------------- checks
    def _check(self, value: torch.Tensor, size: int, name: str) -> torch.Tensor:
        if self.validate_inputs:
            check_last_dim(value, size, name)
            check_finite(value, name)
        return value

    def _cholesky(self, M: torch.Tensor, check: bool | None = None):
        """``(L, ok)`` of ``M``; raises where it is not positive definite
        (with checks on, outside a compiled graph: there they run around it)."""
        L, ok = _linalg.cholesky(M)
        check = self.validate_inputs if check is None else check
        if check and not torch.compiler.is_compiling() and not bool(ok.all()):
            raise ModelError(
                f"the mass matrix is not positive definite at {int((~ok).sum())} "
                "state(s); check the model's inertias and armature"
            )
        return L, ok

    def _solve_mass(self, M, rhs, check: bool | None = None) -> torch.Tensor:
        """``M⁻¹ rhs``; NaN in the batch elements whose ``M`` is not positive
        definite (with checks off), instead of failing the whole batch."""
        L, ok = self._cholesky(M, check)
        sol = _linalg.cholesky_solve(rhs, L)
        return torch.where(ok[..., None, None], sol, torch.nan)

    def _drift_and_gain(self, M, bias, check: bool | None = None):
        """``(−M⁻¹ bias, M⁻¹)`` from one Cholesky factorisation of ``M``."""
        eye = torch.eye(self.nq, dtype=M.dtype, device=M.device).expand_as(M)
        rhs = torch.cat([-bias.unsqueeze(-1), eye], dim=-1)
        sol = self._solve_mass(M, rhs, check)
        return sol[..., 0], sol[..., 1:]

    # ------------------------------------------------------------------ state
    def state(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Stack ``x = [q; q']``: `(..., nq)`, `(..., nq)` -> `(..., 2 nq)` (broadcast)."""
        self._check(q, self.nq, "q")
        self._check(qd, self.nq, "qd")
        try:
            q, qd = torch.broadcast_tensors(q, qd)
        except RuntimeError as e:
            raise ShapeError(
                f"`q` {tuple(q.shape)} and `qd` {tuple(qd.shape)} do not broadcast"
            ) from e
        return torch.cat([q, qd], dim=-1)

    def split_state(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q, q')`` from ``x``: `(..., 2 nq)` -> `(..., nq)`, `(..., nq)`."""
        self._check(x, 2 * self.nq, "x")
        return x[..., : self.nq], x[..., self.nq :]

    # --------------------------------------------------------------- dynamics
    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """``M(q)`` including armature: `(..., nq)` -> `(..., nq, nq)`."""
        return self.rigid_body.mass_matrix(self._check(q, self.nq, "q"))

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``C(q, q') q' + G(q)`` (MuJoCo's ``qfrc_bias``): -> `(..., nq)`."""
        return self.rigid_body.bias(
            self._check(q, self.nq, "q"), self._check(qd, self.nq, "qd")
        )

    def dynamics_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(f(x), g(x))`` from one Cholesky factorisation of ``M``.

        Returns:
            `(..., 2 nq)` and `(..., 2 nq, nq)`.
        """
        q, qd = self.split_state(x)
        M, b = self.rigid_body.mass_matrix_and_bias(q, qd)
        acc, B = self._drift_and_gain(M, b)
        return torch.cat([qd, acc], dim=-1), torch.cat([torch.zeros_like(M), B], dim=-2)

    def second_order_terms(
        self, x: torch.Tensor, *, validate: bool | None = None
    ) -> SecondOrderTerms:
        """``f``, ``g`` and the end-effector (and points') kinematics from one
        kinematics pass.

        The drift acceleration, ``M^{-1}``, ``M``, ``C q' + G`` and the ee site's
        position, Jacobian and ``∂(J q')/∂q`` (:meth:`RigidBodyDynamics.terms`),
        the same for every point in ``points``, for the analytic chain of
        position-only barriers. When ``x`` does not require grad, the result for
        the last ``x`` object is reused while ``x`` is unchanged (several
        constraints of one filter call, and a nominal controller called on the
        same ``x`` before it, share one pass); the input checks run on every
        call.

        Args:
            x: `(..., 2 nq)` states.
            validate: check shape and finiteness of ``x`` (default
                ``validate_inputs``); ``False`` lets a non-finite state give NaN
                in its own batch element.

        Returns:
            :class:`SecondOrderTerms`.
        """
        compiling = torch.compiler.is_compiling()
        check = self.validate_inputs if validate is None else bool(validate)
        check = check and not compiling  # compiled callers check x beforehand
        if check:
            check_last_dim(x, 2 * self.nq, "x")
            check_finite(x, "x")
        cached = None if compiling else self.cached_terms(x)
        if cached is not None:
            return cached
        core = self._compiled_terms
        if (
            core is not None
            and not compiling
            and x.dtype == torch.float64
            and not (x.requires_grad and torch.is_grad_enabled())
        ):
            with torch.no_grad():
                out = core(x)
            # x is finite here: a non-finite M⁻¹ means M is not positive definite
            if check and not bool(torch.isfinite(out.B).all()):
                self._cholesky(out.mass_matrix, True)  # raises, naming the count
        elif compiling:  # traced once per x in an exported step (trace_memo)
            out = once(self, x, lambda: self._second_order_pass(x, check))
        else:
            out = self._second_order_pass(x, check)
        if not compiling:
            # an inference tensor keeps no version counter: nothing to key on
            keep = not (x.requires_grad or x.is_inference())
            self._terms_cache = (x, x._version, out) if keep else None
        return out

    def compile(self, **options) -> Manipulator:
        """``torch.compile`` the kinematics pass of :meth:`second_order_terms`
        (``M``, ``C q' + G``, the end-effector and point terms, ``M⁻¹`` and the
        drift: one fused graph) for its no-grad float64 calls; gradient calls
        stay eager. Everything that shares the pass (the nominal controller, a
        filter's constraints, the MuJoCo loop) then gets the compiled one.
        Equal to the eager pass to rounding (tested to 1e-10). Compiling takes
        tens of seconds on first use, and again for new batch shapes unless
        ``dynamic=True``; :meth:`set_points` drops it.

        Args:
            options: ``torch.compile`` options, on top of torchcbf's defaults
                (:func:`torchcbf.fastpath.compiled.compile_fn`).

        Returns:
            ``self``.
        """
        # checks run around the graph; inside, the Cholesky is elementwise (_linalg)
        pass_ = functools.partial(self._second_order_pass, check=False)
        self._compiled_terms = compile_fn(pass_, options)
        return self

    def _second_order_pass(self, x: torch.Tensor, check: bool) -> SecondOrderTerms:
        q, qd = x[..., : self.nq], x[..., self.nq :]
        ee = self._ee
        t = self.rigid_body.terms(q, qd, (ee.link, ee.offset), self._points)
        acc, B = self._drift_and_gain(t.mass_matrix, t.bias, check)
        return SecondOrderTerms(acc, B, t.site, t.mass_matrix, t.bias, t.points)

    def cached_terms(self, x: torch.Tensor) -> SecondOrderTerms | None:
        """The :meth:`second_order_terms` of the last call if it was made on this
        very tensor ``x``, unchanged since and without grad; else ``None``
        (computes nothing)."""
        cache = self._terms_cache
        if (
            cache is not None
            and cache[0] is x
            and cache[1] == x._version
            and not x.requires_grad
        ):
            return cache[2]
        return None

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``[q'; −M^{-1}(C q' + G)]``: `(..., 2 nq)` -> `(..., 2 nq)`."""
        q, qd = self.split_state(x)
        M, b = self.rigid_body.mass_matrix_and_bias(q, qd)
        qdd = -self._solve_mass(M, b.unsqueeze(-1)).squeeze(-1)
        return torch.cat([qd, qdd], dim=-1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input gain ``[0; M^{-1}]``: `(..., 2 nq)` -> `(..., 2 nq, nq)`."""
        q, _ = self.split_state(x)
        M = self.rigid_body.mass_matrix(q)
        eye = torch.eye(self.nq, dtype=x.dtype, device=x.device).expand_as(M)
        return torch.cat([torch.zeros_like(M), self._solve_mass(M, eye)], -2)

    def D(self, x: torch.Tensor) -> torch.Tensor:
        """Disturbance map ``[0; I_nq]``: `(..., 2 nq)` -> `(..., 2 nq, nq)`."""
        n = 2 * self.nq
        self._check(x, n, "x")
        D = self._D.to(dtype=x.dtype, device=x.device)
        return D.expand(*x.shape[:-1], n, self.nq)

    def forward_dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Joint accelerations ``q'' = M^{-1}(u − C q' − G)``: -> `(..., nq)`.

        Args:
            x: `(..., 2 nq)` state.
            u: `(..., nq)` joint torques (broadcast against ``x``).
        """
        q, qd = self.split_state(x)
        self._check(u, self.nq, "u")
        M, b = self.rigid_body.mass_matrix_and_bias(q, qd)
        rhs = (u - b).unsqueeze(-1)
        M = M.expand(*rhs.shape[:-2], self.nq, self.nq)
        return self._solve_mass(M, rhs)[..., 0]

    def dynamics(
        self, x: torch.Tensor, u: torch.Tensor, delta: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x' = f(x) + g(x) u + D δ`` with one solve: -> `(..., 2 nq)`."""
        qdd = self.forward_dynamics(x, u)
        if delta is not None:
            qdd = qdd + self._check(delta, self.nq, "delta")
        qd = x[..., self.nq :].expand(*qdd.shape[:-1], self.nq)
        return torch.cat([qd, qdd], dim=-1)

    # ------------------------------------------------------------- kinematics
    def ee_position(self, q: torch.Tensor) -> torch.Tensor:
        """World position of the ``ee_site``: `(..., nq)` -> `(..., 3)`.

        A fused forward kinematics of the site
        (:class:`~torchcbf.dynamics.rigid_body.SitePosition`), differentiable to
        any order; it equals the pytorch-kinematics chain to rounding.
        """
        self._check(q, self.nq, "q")
        return self._ee(q)

    def _ee_position_pk(self, q: torch.Tensor) -> torch.Tensor:
        """``ee_position`` by the pytorch-kinematics chain (the reference).

        pytorch-kinematics rotates a joint by ``q`` about an axis through its
        body's origin; MuJoCo by ``q - ref`` about the joint's ``pos``. The
        reference is given ``q - ref`` and refuses joints off their body's
        origin."""
        if self.mjcf_path is None:
            raise ModelError(
                "the pytorch-kinematics reference chain reads the MJCF file; this "
                "Manipulator was built from an MjModel"
            )
        if np.any(self.model.jnt_pos != 0.0):
            raise ModelError(
                "the pytorch-kinematics reference chain takes every joint through "
                "its body's origin; this model has joints with a nonzero `pos`"
            )
        if self._pk_chain is None:
            self._pk_chain = build_kinematic_chain(self.mjcf_path, self.model)
        chain = self._pk_chain
        if chain.device != q.device:
            self._pk_chain = chain = chain.to(device=q.device)
        ref = torch.as_tensor(self.model.qpos0, dtype=chain.dtype, device=q.device)
        th = q.reshape(-1, self.nq).to(chain.dtype) - ref
        T = chain.forward_kinematics_tensor(th, analytical_grad=False)
        index = int(chain.frame_to_idx[self.ee_site])
        return T[index, :, :3, 3].to(q.dtype).reshape(*q.shape[:-1], 3)


def _check_per_link(per_link: int) -> None:
    if not isinstance(per_link, int) or per_link < 1:
        raise ConfigurationError(f"expected `per_link` >= 1, got {per_link!r}")


def _geom_points(
    model: mujoco.MjModel, g: int, per_link: int, group: int | None
) -> list[tuple[tuple[float, float, float], float]]:
    """``(offset in the geom's body frame, radius)`` of the points standing for
    geom ``g``: along a capsule's or cylinder's axis, a sphere's centre; none
    for other shapes or another ``group``."""
    if group is not None and int(model.geom_group[g]) != group:
        return []
    gtype = int(model.geom_type[g])
    centre = np.asarray(model.geom_pos[g], dtype=np.float64)
    radius = float(model.geom_size[g, 0])
    if gtype == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return [(tuple(float(x) for x in centre), radius)]
    if gtype not in (
        int(mujoco.mjtGeom.mjGEOM_CAPSULE),
        int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    ):
        return []
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(model.geom_quat[g], dtype=np.float64))
    half = float(model.geom_size[g, 1]) * rot.reshape(3, 3)[:, 2]  # along geom z
    ts = [0.0] if per_link == 1 else np.linspace(-1.0, 1.0, per_link)
    return [(tuple(float(x) for x in centre + t * half), radius) for t in ts]
