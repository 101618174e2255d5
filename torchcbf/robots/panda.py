"""The Franka Emika Panda as a control-affine system.

State ``x = (q, q')`` in R^14, input the joint torques ``τ`` in R^7:

    q'' = M(q)^{-1} (τ − C(q, q') q' − G(q)) + δ,

so ``f = [q'; −M^{-1}(C q' + G)]``, ``g = [0; M^{-1}]`` and ``D = [0; I_7]``
(``δ = −M^{-1} τ_d`` is the acceleration-level disturbance). ``M`` includes
MuJoCo's armature. Dynamics come from :class:`~torchcbf.dynamics.RigidBodyDynamics`
on the compiled MJCF, the end-effector position from a fused forward kinematics
of the same model (checked against a pytorch-kinematics chain of the same file).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import mujoco
import numpy as np
import torch

from torchcbf._validation import check_finite, check_last_dim
from torchcbf.dynamics.rigid_body import (
    RigidBodyDynamics,
    SitePosition,
    SiteTerms,
    spd_solve,
)
from torchcbf.errors import ModelError, ShapeError
from torchcbf.fastpath.compiled import compile_fn
from torchcbf.systems.control_affine import ControlAffineSystem

if TYPE_CHECKING:
    import pytorch_kinematics as pk
    import pytorch_kinematics.transforms as pk_tf

DEFAULT_MJCF = Path(__file__).with_name("panda.xml")


def _build_kinematic_chain(path: Path, model: mujoco.MjModel) -> pk.Chain:
    """A float64 pytorch-kinematics chain of the MJCF at ``path``.

    ``build_chain_from_mjcf`` stores the frame offsets in float32 (an error of
    ~1e-8 m); they are replaced by the float64 numbers of the compiled model
    before the chain is rebuilt in float64.
    """
    # Imported here: pytorch-kinematics takes seconds to import and only the
    # Panda's MJCF loading needs it, not ``import torchcbf``.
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


class SecondOrderTerms(NamedTuple):
    """Everything the analytic barrier chain needs at ``x``, from one pass.

    Attributes:
        acc: `(..., 7)` drift acceleration ``−M^{-1}(C q' + G)``.
        B: `(..., 7, 7)` input gain ``M^{-1}``.
        ee: the end-effector site's :class:`~torchcbf.dynamics.SiteTerms`.
        mass_matrix: `(..., 7, 7)` ``M(q)``.
        bias: `(..., 7)` ``C(q, q') q' + G(q)``.
    """

    acc: torch.Tensor
    B: torch.Tensor
    ee: SiteTerms
    mass_matrix: torch.Tensor
    bias: torch.Tensor


class Panda(ControlAffineSystem):
    """Franka Emika Panda: `n = 14` states, `s = 7` torques, `p = 7` disturbances.

    Args:
        mjcf_path: MJCF file; default the in-repo ``panda.xml``. Any 7-joint
            serial hinge chain with torque actuators works.
        ee_site: name of the MJCF site used as the end effector.
        validate_inputs: check shapes and finiteness of every tensor argument
            (turn off in hot loops once the inputs are known to be sound).

    Attributes:
        model: the compiled ``mujoco.MjModel``.
        mjcf_path: resolved :class:`~pathlib.Path` of the MJCF.
        ee_site: the end-effector site name.
        rigid_body: the :class:`~torchcbf.dynamics.RigidBodyDynamics` module.
        torque_limits, q_min, q_max: `(7,)` float64 buffers (``inf`` where the
            MJCF sets no limit).

    Raises:
        ModelError: the file is missing or does not compile, the model is not
            a 7-joint hinge chain, or ``ee_site`` is not one of its sites.

    Example:
        >>> import torch
        >>> from torchcbf.robots import Panda
        >>> from torchcbf.sim import PANDA_Q0
        >>> panda = Panda()
        >>> q = torch.tensor(PANDA_Q0, dtype=torch.float64)
        >>> x = panda.state(q, torch.zeros(7, dtype=torch.float64))  # [q, q']
        >>> panda.f(x).shape, panda.g(x).shape, panda.D(x).shape
        (torch.Size([14]), torch.Size([14, 7]), torch.Size([14, 7]))
        >>> panda.ee_position(q).round(decimals=3).tolist()  # the TCP, metres
        [0.43, 0.0, 0.611]
        >>> panda.torque_limits.tolist()
        [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

        Gravity compensation ``u = C q' + G`` holds the arm still:

        >>> u = panda.bias(q, torch.zeros(7, dtype=torch.float64))
        >>> float(panda.forward_dynamics(x, u).abs().max())
        0.0
    """

    nq = 7
    second_order = True  # f = [q'; a], g = [0; B], D = [0; I]: the chain's fast path

    def __init__(
        self,
        mjcf_path: str | Path | None = None,
        ee_site: str = "tcp",
        *,
        validate_inputs: bool = True,
    ) -> None:
        super().__init__(14, 7, 7)
        path = DEFAULT_MJCF if mjcf_path is None else Path(mjcf_path)
        if not path.is_file():
            raise ModelError(
                f"`mjcf_path` {str(path)!r} does not exist or is not a file"
            )
        try:
            model = mujoco.MjModel.from_xml_path(str(path))
        except Exception as e:
            raise ModelError(f"could not compile `mjcf_path` {str(path)!r}: {e}") from e
        if model.nv != self.nq:
            raise ModelError(
                f"expected a model with {self.nq} joints at `mjcf_path` {str(path)!r}, "
                f"got nv={model.nv}"
            )
        site_names = [model.site(s).name for s in range(model.nsite)]
        if ee_site not in site_names:
            raise ModelError(
                f"`ee_site` {ee_site!r} is not a site of {path.name}; available sites: "
                f"{site_names}"
            )
        self.model = model
        self.mjcf_path = path.resolve()
        self.ee_site = ee_site
        self.validate_inputs = validate_inputs
        self.rigid_body = RigidBodyDynamics(model)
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
        self.register_buffer("torque_limits", torch.as_tensor(_torque_limits(model)))
        D = torch.zeros(14, 7, dtype=f64)
        D[7:] = torch.eye(7, dtype=f64)
        self.register_buffer("_D", D)

    # ----------------------------------------------------------------- checks
    def _check(self, value: torch.Tensor, size: int, name: str) -> torch.Tensor:
        if self.validate_inputs:
            check_last_dim(value, size, name)
            check_finite(value, name)
        return value

    def _cholesky(self, M: torch.Tensor, check: bool | None = None) -> torch.Tensor:
        # cholesky_ex does not raise: with checks off a non-finite state yields
        # NaN in its own batch element instead of failing the whole batch.
        L, info = torch.linalg.cholesky_ex(M)
        check = self.validate_inputs if check is None else check
        if check and bool((info != 0).any()):
            raise ModelError(
                f"the mass matrix is not positive definite at {int((info != 0).sum())} "
                "state(s); check the model's inertias and armature"
            )
        return L

    def _drift_and_gain(self, M, bias, check: bool | None = None):
        """``(−M⁻¹ bias, M⁻¹)`` from one Cholesky factorisation of ``M``."""
        eye = torch.eye(7, dtype=M.dtype, device=M.device).expand_as(M)
        rhs = torch.cat([-bias.unsqueeze(-1), eye], dim=-1)
        if torch.compiler.is_compiling():  # fused into the graph's loops
            sol, _ = spd_solve(M, rhs)  # callers check the state beforehand
        else:
            sol = torch.cholesky_solve(rhs, self._cholesky(M, check))
        return sol[..., 0], sol[..., 1:]

    # ------------------------------------------------------------------ state
    def state(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Stack ``x = [q; q']``: `(..., 7)`, `(..., 7)` -> `(..., 14)` (broadcast)."""
        self._check(q, 7, "q")
        self._check(qd, 7, "qd")
        try:
            q, qd = torch.broadcast_tensors(q, qd)
        except RuntimeError as e:
            raise ShapeError(
                f"`q` {tuple(q.shape)} and `qd` {tuple(qd.shape)} do not broadcast"
            ) from e
        return torch.cat([q, qd], dim=-1)

    def split_state(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q, q')`` from ``x``: `(..., 14)` -> `(..., 7)`, `(..., 7)`."""
        self._check(x, 14, "x")
        return x[..., :7], x[..., 7:]

    # --------------------------------------------------------------- dynamics
    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """``M(q)`` including armature: `(..., 7)` -> `(..., 7, 7)`."""
        return self.rigid_body.mass_matrix(self._check(q, 7, "q"))

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``C(q, q') q' + G(q)`` (MuJoCo's ``qfrc_bias``): -> `(..., 7)`."""
        return self.rigid_body.bias(self._check(q, 7, "q"), self._check(qd, 7, "qd"))

    def dynamics_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(f(x), g(x))`` from one Cholesky factorisation of ``M``.

        Returns:
            `(..., 14)` and `(..., 14, 7)`.
        """
        q, qd = self.split_state(x)
        M, b = self.rigid_body.mass_matrix_and_bias(q, qd)
        acc, B = self._drift_and_gain(M, b)
        return torch.cat([qd, acc], dim=-1), torch.cat([torch.zeros_like(M), B], dim=-2)

    def second_order_terms(
        self, x: torch.Tensor, *, validate: bool | None = None
    ) -> SecondOrderTerms:
        """``f``, ``g`` and the end-effector kinematics from one kinematics pass.

        The drift acceleration, ``M^{-1}``, ``M``, ``C q' + G`` and the ee site's
        position, Jacobian and ``∂(J q')/∂q`` (:meth:`RigidBodyDynamics.terms`),
        for the analytic chain of position-only barriers. When ``x`` does not
        require grad, the result for the last ``x`` object is reused while ``x``
        is unchanged (several constraints of one filter call, and a nominal
        controller called on the same ``x`` before it, share one pass); the
        input checks run on every call.

        Args:
            x: `(..., 14)` states.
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
            check_last_dim(x, 14, "x")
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
        else:
            out = self._second_order_pass(x, check)
        if not compiling:
            self._terms_cache = None if x.requires_grad else (x, x._version, out)
        return out

    def compile(self, **options) -> Panda:
        """``torch.compile`` the kinematics pass of :meth:`second_order_terms`
        (``M``, ``C q' + G``, the end-effector terms, ``M⁻¹`` and the drift: one
        fused graph) for its no-grad float64 calls; gradient calls stay eager.
        Everything that shares the pass (the nominal controller, a filter's
        constraints, the MuJoCo loop) then gets the compiled one. Equal to the
        eager pass to rounding (tested to 1e-10). Compiling takes tens of
        seconds on first use, and again for new batch shapes unless
        ``dynamic=True``.

        Args:
            options: ``torch.compile`` options, on top of torchcbf's defaults
                (:func:`torchcbf.fastpath.compiled.compile_fn`).

        Returns:
            ``self``.
        """
        # checks run around the graph; inside, the Cholesky is the fused spd_solve
        pass_ = functools.partial(self._second_order_pass, check=False)
        self._compiled_terms = compile_fn(pass_, options)
        return self

    def _second_order_pass(self, x: torch.Tensor, check: bool) -> SecondOrderTerms:
        q, qd = x[..., :7], x[..., 7:]
        ee = self._ee
        t = self.rigid_body.terms(q, qd, (ee.link, ee.offset))
        acc, B = self._drift_and_gain(t.mass_matrix, t.bias, check)
        return SecondOrderTerms(acc, B, t.site, t.mass_matrix, t.bias)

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
        """Drift ``[q'; −M^{-1}(C q' + G)]``: `(..., 14)` -> `(..., 14)`."""
        q, qd = self.split_state(x)
        M, b = self.rigid_body.mass_matrix_and_bias(q, qd)
        qdd = -torch.cholesky_solve(b.unsqueeze(-1), self._cholesky(M)).squeeze(-1)
        return torch.cat([qd, qdd], dim=-1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input gain ``[0; M^{-1}]``: `(..., 14)` -> `(..., 14, 7)`."""
        q, _ = self.split_state(x)
        M = self.rigid_body.mass_matrix(q)
        eye = torch.eye(7, dtype=x.dtype, device=x.device).expand_as(M)
        return torch.cat(
            [torch.zeros_like(M), torch.cholesky_solve(eye, self._cholesky(M))], -2
        )

    def D(self, x: torch.Tensor) -> torch.Tensor:
        """Disturbance map ``[0; I_7]``: `(..., 14)` -> `(..., 14, 7)`."""
        self._check(x, 14, "x")
        D = self._D.to(dtype=x.dtype, device=x.device)
        return D.expand(*x.shape[:-1], 14, 7)

    def forward_dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Joint accelerations ``q'' = M^{-1}(u − C q' − G)``: -> `(..., 7)`.

        Args:
            x: `(..., 14)` state.
            u: `(..., 7)` joint torques (broadcast against ``x``).
        """
        q, qd = self.split_state(x)
        self._check(u, 7, "u")
        M, b = self.rigid_body.mass_matrix_and_bias(q, qd)
        rhs = (u - b).unsqueeze(-1)
        return torch.cholesky_solve(
            rhs, self._cholesky(M.expand(*rhs.shape[:-2], 7, 7))
        )[..., 0]

    def dynamics(
        self, x: torch.Tensor, u: torch.Tensor, delta: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x' = f(x) + g(x) u + D δ`` with one solve: -> `(..., 14)`."""
        qdd = self.forward_dynamics(x, u)
        if delta is not None:
            qdd = qdd + self._check(delta, 7, "delta")
        qd = x[..., 7:].expand(*qdd.shape[:-1], 7)
        return torch.cat([qd, qdd], dim=-1)

    # ------------------------------------------------------------- kinematics
    def ee_position(self, q: torch.Tensor) -> torch.Tensor:
        """World position of the ``ee_site``: `(..., 7)` -> `(..., 3)`.

        A fused forward kinematics of the site
        (:class:`~torchcbf.dynamics.rigid_body.SitePosition`), differentiable to
        any order; it equals the pytorch-kinematics chain to rounding.
        """
        self._check(q, 7, "q")
        return self._ee(q)

    def _ee_position_pk(self, q: torch.Tensor) -> torch.Tensor:
        """``ee_position`` by the pytorch-kinematics chain (the reference)."""
        if self._pk_chain is None:
            self._pk_chain = _build_kinematic_chain(self.mjcf_path, self.model)
        chain = self._pk_chain
        if chain.device != q.device:
            self._pk_chain = chain = chain.to(device=q.device)
        th = q.reshape(-1, 7).to(chain.dtype)
        T = chain.forward_kinematics_tensor(th, analytical_grad=False)
        index = int(chain.frame_to_idx[self.ee_site])
        return T[index, :, :3, 3].to(q.dtype).reshape(*q.shape[:-1], 3)


def _torque_limits(model: mujoco.MjModel) -> np.ndarray:
    """Per-joint torque bound from the joint actuators' control ranges and gears."""
    limits = np.full(model.nv, np.inf)
    joint_trn = int(mujoco.mjtTrn.mjTRN_JOINT)
    for a in range(model.nu):
        if (
            int(model.actuator_trntype[a]) != joint_trn
            or not model.actuator_ctrllimited[a]
        ):
            continue
        j = int(model.actuator_trnid[a, 0])
        lo, hi = model.actuator_ctrlrange[a]
        bound = min(abs(lo), abs(hi)) * abs(model.actuator_gear[a, 0])
        limits[int(model.jnt_dofadr[j])] = min(limits[int(model.jnt_dofadr[j])], bound)
    return limits
