"""Batched, differentiable rigid-body dynamics of a serial hinge chain.

``M(q) q'' + C(q, q') q' + G(q) = τ``. Every quantity is formed in world
coordinates with spatial (Plücker) vectors at the world origin, so the
composite-rigid-body algorithm (``M``) and the recursive Newton-Euler
algorithm with ``q'' = 0`` (``C q' + G``) reduce to prefix and suffix sums over
the links; only the forward kinematics loops over the links. The numbers come
from a compiled ``mujoco.MjModel`` and match ``mj_fullM`` (armature included)
and ``qfrc_bias``.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
import torch
from torch import nn

from torchcbf.errors import ModelError

_JOINT_TYPE_NAMES = {
    int(mujoco.mjtJoint.mjJNT_FREE): "free",
    int(mujoco.mjtJoint.mjJNT_BALL): "ball",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
}


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _body_name(model: mujoco.MjModel, body: int) -> str:
    return model.body(body).name or f"<body {body}>"


def _check_joints(model: mujoco.MjModel) -> None:
    """Refuse every joint but a hinge, naming the joint and its type."""
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    for j in range(model.njnt):
        jtype = int(model.jnt_type[j])
        if jtype == hinge:
            continue
        kind = _JOINT_TYPE_NAMES.get(jtype, str(jtype))
        why = {
            "free": "a floating base is not a fixed-base arm",
            "ball": "it has three rotational degrees of freedom",
            "slide": "a prismatic joint is not a hinge",
        }.get(kind, "unknown joint type")
        raise ModelError(
            f"joint {model.joint(j).name or j!r} is a {kind} joint ({why}); only "
            f"a serial chain of hinge joints is supported (one angle per joint, "
            f"nq == nv; this model has nq={model.nq}, nv={model.nv})"
        )
    if model.nv == 0:
        raise ModelError("the model has no joints")
    if not np.array_equal(model.jnt_dofadr, np.arange(model.nv)):
        raise ModelError("expected joint k to own degree of freedom k")


def _link_poses(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Which link every body is welded to and its pose in that link's frame.

    ``link[b]``: the link (joint index) body ``b`` moves with, ``-1`` for the
    fixed base; ``pose_R[b]``, ``pose_p[b]``: body ``b``'s frame in that link's
    frame (for a jointed body, the identity: its frame is the link frame).
    ``fixed_R[k]``, ``fixed_p[k]``: link ``k``'s frame in link ``k - 1``'s at
    ``q_k = 0``. Refuses a body with several joints and a kinematic tree.
    """
    nv = model.nv
    link = np.full(model.nbody, -1, dtype=int)
    pose_R = [np.eye(3)] * model.nbody
    pose_p = [np.zeros(3)] * model.nbody
    joint_body = np.full(nv, -1, dtype=int)
    fixed_R, fixed_p = np.zeros((nv, 3, 3)), np.zeros((nv, 3))
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        R = pose_R[parent] @ _quat_to_mat(model.body_quat[b])
        p = pose_R[parent] @ np.asarray(model.body_pos[b], np.float64) + pose_p[parent]
        njnt = int(model.body_jntnum[b])
        if njnt > 1:
            raise ModelError(
                f"body {_body_name(model, b)!r} has {njnt} joints; expected at most one"
            )
        if njnt == 0:
            link[b], pose_R[b], pose_p[b] = link[parent], R, p
            continue
        k = int(model.body_jntadr[b])
        if link[parent] != k - 1:
            _refuse_tree(model, joint_body, link[parent], b)
        joint_body[k] = b
        fixed_R[k], fixed_p[k] = R, p
        link[b], pose_R[b], pose_p[b] = k, np.eye(3), np.zeros(3)
    return {
        "link": link,
        "pose_R": pose_R,
        "pose_p": pose_p,
        "joint_body": joint_body,
        "fixed_R": fixed_R,
        "fixed_p": fixed_p,
    }


def _refuse_tree(model, joint_body: np.ndarray, parent_link: int, body: int) -> None:
    """Raise for a jointed ``body`` that does not continue the chain: MuJoCo
    numbers joints depth first, so in a serial chain joint ``k``'s parent link
    is ``k - 1``; otherwise the parent link already has a jointed child."""
    parent = (
        "the world"
        if parent_link < 0
        else repr(_body_name(model, int(joint_body[parent_link])))
    )
    siblings = [
        _body_name(model, int(b))
        for k, b in enumerate(joint_body)
        if b >= 0 and (k == 0 if parent_link < 0 else k == parent_link + 1)
    ]
    raise ModelError(
        f"the model is a kinematic tree, not a serial chain: {parent} carries "
        f"jointed child bodies {siblings} and {_body_name(model, body)!r}; only "
        "a serial chain of hinge joints is supported"
    )


def _lumped_inertia(model: mujoco.MjModel, poses: dict) -> dict[str, np.ndarray]:
    """Every body's inertia lumped into its link (bodies welded to the world
    are the fixed base and never enter the joint-space dynamics): mass, COM and
    inertia about the COM, in link axes."""
    nv = model.nv
    link, pose_R, pose_p = poses["link"], poses["pose_R"], poses["pose_p"]
    mass = np.zeros(nv)
    first_moment = np.zeros((nv, 3))
    inertia_origin = np.zeros((nv, 3, 3))  # about the link origin, link axes
    for b in range(1, model.nbody):
        k = link[b]
        if k < 0:
            continue
        m = float(model.body_mass[b])
        R = pose_R[b] @ _quat_to_mat(model.body_iquat[b])
        c = pose_R[b] @ model.body_ipos[b] + pose_p[b]
        Ic = R @ np.diag(model.body_inertia[b]) @ R.T
        mass[k] += m
        first_moment[k] += m * c
        inertia_origin[k] += Ic + m * (_skew(c) @ _skew(c).T)
    com = np.where(
        mass[:, None] > 0, first_moment / np.maximum(mass, 1e-300)[:, None], 0
    )
    inertia_com = np.stack(
        [
            inertia_origin[k] - mass[k] * (_skew(com[k]) @ _skew(com[k]).T)
            for k in range(nv)
        ]
    )
    return {"mass": mass, "com": com, "inertia_com": inertia_com}


def _fold_reference_angles(fixed_R, fixed_p, axis, anchor, ref):
    """The fixed poses with each joint's reference angle folded in.

    MuJoCo rotates hinge ``k`` by ``q_k - ref_k`` (``ref`` = ``qpos0``, the
    joint's ``ref`` attribute): the body sits at its MJCF pose when
    ``q_k = ref_k``. A rotation about one axis through one anchor composes by
    adding angles, so ``F J(q - ref) = (F J(-ref)) J(q)`` and every consumer
    of the chain keeps rotating by ``q`` itself. ``J(t)`` maps ``x`` to
    ``Rot(t) (x - a) + a``.
    """
    R_out, p_out = fixed_R.copy(), fixed_p.copy()
    for k, angle in enumerate(np.asarray(ref, dtype=np.float64)):
        if angle == 0.0:
            continue
        quat, rot = np.zeros(4), np.zeros(9)
        mujoco.mju_axisAngle2Quat(quat, axis[k], -angle)
        mujoco.mju_quat2Mat(rot, quat)
        rot = rot.reshape(3, 3)
        R_out[k] = fixed_R[k] @ rot
        p_out[k] = fixed_p[k] + fixed_R[k] @ (anchor[k] - rot @ anchor[k])
    return R_out, p_out


def chain_from_model(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Read the serial hinge chain of ``model`` and lump jointless bodies.

    Returns numpy arrays (float64) describing each link ``k`` (the body of
    hinge ``k`` plus every jointless body welded to it): its fixed pose in the
    parent link at ``q_k = 0`` (``R0``, ``p0``; a joint's ``ref`` folded in),
    joint axis and anchor in the link frame, mass, COM and inertia about the
    COM in link axes, armature and gravity. Link 0's "parent link" is the
    world: its fixed pose passes through any bodies welded to the world.

    Raises:
        ModelError: a free, ball or slide joint, a body with several joints, a
            kinematic tree (a link with two jointed child bodies), no joints.
    """
    _check_joints(model)
    poses = _link_poses(model)
    inertia = _lumped_inertia(model, poses)
    gravity = np.asarray(model.opt.gravity, dtype=np.float64).copy()
    if model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
        gravity[:] = 0.0
    axis = np.asarray(model.jnt_axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    anchor = np.asarray(model.jnt_pos, dtype=np.float64)
    fixed_R, fixed_p = _fold_reference_angles(
        poses["fixed_R"], poses["fixed_p"], axis, anchor, model.qpos0
    )
    return {
        "fixed_R": fixed_R,
        "fixed_p": fixed_p,
        "axis": axis,
        "anchor": anchor,
        **inertia,
        "armature": np.asarray(model.dof_armature, dtype=np.float64),
        "gravity": gravity,
        "joint_body": poses["joint_body"],
        "body_link": poses["link"],
        "body_R": np.stack(poses["pose_R"]),
        "body_p": np.stack(poses["pose_p"]),
    }


class SiteTerms(NamedTuple):
    """Kinematics of a site, per joint ``k`` (rows follow the joints).

    Attributes:
        p: `(..., 3)` world position ``p(q)``.
        J: `(..., nv, 3)` ``∂p/∂q_k`` (the transposed translational Jacobian;
            zero for joints after the site's link).
        v: `(..., 3)` site velocity ``J q'``.
        dv_dq: `(..., nv, 3)` ``∂(J q')/∂q_k``, so ``Σ_k dv_dq_k q'_k = J' q'``.
    """

    p: torch.Tensor
    J: torch.Tensor
    v: torch.Tensor
    dv_dq: torch.Tensor


class DynamicsTerms(NamedTuple):
    """``M(q)``, ``C(q, q') q' + G(q)`` and site kinematics from one pass.

    Attributes:
        mass_matrix: `(..., nv, nv)`.
        bias: `(..., nv)`.
        site: one site's :class:`SiteTerms` (``None`` when not asked for).
        points: a :class:`LinkPoints` set's :class:`SiteTerms`, batched over
            its ``K`` points: ``p`` `(..., K, 3)`, ``J`` `(..., K, nv, 3)`,
            ``v`` `(..., K, 3)`, ``dv_dq`` `(..., K, nv, 3)` (``None`` when not
            asked for).
    """

    mass_matrix: torch.Tensor
    bias: torch.Tensor
    site: SiteTerms | None
    points: SiteTerms | None = None


# Internally every per-link quantity is laid out batch-last: a vector field of
# the links is `(nv, 3, B)`, a matrix field `(nv, 3, 3, B)`, with the batch
# flattened into the contiguous last dimension. Elementwise work then runs over
# long contiguous rows (3-vectors in the last dimension make cross products and
# 3x3 products tiny strided kernels), and the sums over links are one small
# matrix product each.
_ELEMENTWISE_CROSS_MIN_BATCH = 512


def _elementwise(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether the 3-vector products below are written out entry by entry:
    eagerly from a batch of 512 on (measured faster there, slower below), and
    always when compiled (one fused loop either way; no branch on the batch
    size, so an export with a dynamic batch has no guard on it)."""
    return torch.compiler.is_compiling() or max(a.shape[-1], b.shape[-1]) >= (
        _ELEMENTWISE_CROSS_MIN_BATCH
    )


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a × b`` over dim -2 of batch-last `(..., 3, B)` tensors (broadcast)."""
    if _elementwise(a, b):
        a0, a1, a2 = a.unbind(-2)
        b0, b1, b2 = b.unbind(-2)
        return torch.stack(
            (
                torch.addcmul(a1 * b2, a2, b1, value=-1.0),
                torch.addcmul(a2 * b0, a0, b2, value=-1.0),
                torch.addcmul(a0 * b1, a1, b0, value=-1.0),
            ),
            -2,
        )
    return torch.linalg.cross(a, b, dim=-2)


def _matvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``A v``: `(..., 3, 3, B)`, `(..., 3, B)` -> `(..., 3, B)`."""
    if not _elementwise(A, v):
        return (A * v.unsqueeze(-3)).sum(-2)
    out = A[..., 0, :] * v[..., 0:1, :]
    out = torch.addcmul(out, A[..., 1, :], v[..., 1:2, :])
    return torch.addcmul(out, A[..., 2, :], v[..., 2:3, :])


def _matmul(A: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """``A C``: `(..., 3, 3, B)` twice -> `(..., 3, 3, B)`."""
    if not _elementwise(A, C):
        return (A.unsqueeze(-2) * C.unsqueeze(-4)).sum(-3)
    out = A[..., :, 0:1, :] * C[..., 0:1, :, :]
    out = torch.addcmul(out, A[..., :, 1:2, :], C[..., 1:2, :, :])
    return torch.addcmul(out, A[..., :, 2:3, :], C[..., 2:3, :, :])


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-2)


def _link_sum(c: dict, kind: str, x: torch.Tensor) -> torch.Tensor:
    """Prefix (``"_prefix"``: ``Σ_{j≤k}``), suffix (``"_suffix"``: ``Σ_{j≥k}``) or
    strict prefix (``"_before"``: ``Σ_{j<k}``) sum over the links (dim 0) of
    ``x``: one GEMM with the 0/1 matrix ``c[kind]`` (a fusable chain of adds
    when compiled)."""
    if torch.compiler.is_compiling():
        xs = x.unbind(0)
        n = len(xs)
        rows: list[torch.Tensor] = []
        if kind == "_suffix":
            acc = xs[-1]
            rows.append(acc)
            for k in range(n - 2, -1, -1):
                acc = acc + xs[k]
                rows.append(acc)
            rows.reverse()
        else:
            acc = torch.zeros_like(xs[0]) if kind == "_before" else xs[0]
            rows.append(acc)
            for k in range(1, n):
                acc = acc + (xs[k - 1] if kind == "_before" else xs[k])
                rows.append(acc)
        return torch.stack(rows, 0)
    return (c[kind] @ x.reshape(x.shape[0], -1)).reshape(x.shape)


def _batch_last(x: torch.Tensor) -> torch.Tensor:
    """`(..., n)` -> contiguous `(n, B)`."""
    return x.reshape(-1, x.shape[-1]).t().contiguous()


def _batch_first(x: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """Batch-last `(a, b, .., B)` -> contiguous `(*batch, a, b, ..)`."""
    d = x.dim()
    return x.permute(d - 1, *range(d - 1)).reshape(*batch, *x.shape[:-1]).contiguous()


class RigidBodyDynamics(nn.Module):
    """Joint-space dynamics ``M(q)``, ``C(q, q') q' + G(q)`` of a serial hinge chain.

    Built from a compiled ``mujoco.MjModel``: every jointed body is one link,
    jointless bodies are merged rigidly into the link they hang from, bodies
    welded to the world form the fixed base. All constants are float64
    buffers (move with ``.to()``); inputs of another dtype or device use
    converted copies.

    Args:
        model: a compiled MuJoCo model whose joints are all hinges forming one
            serial chain (joint ``k`` the only joint below joint ``k-1``).

    Raises:
        ModelError: for other joint types, several joints on one body or a
            branching chain.

    Example:
        A 2 kg ball on a massless rod of 0.5 m (armature 0.1), against MuJoCo:

        >>> import mujoco, torch
        >>> from torchcbf.dynamics import RigidBodyDynamics
        >>> model = mujoco.MjModel.from_xml_string(
        ...     '<mujoco><worldbody><body><joint axis="0 1 0" armature="0.1"/>'
        ...     '<geom type="sphere" size="0.01" pos="0.5 0 0" mass="2"/>'
        ...     '</body></worldbody></mujoco>')
        >>> dyn = RigidBodyDynamics(model)
        >>> q = torch.tensor([[0.0], [1.0]], dtype=torch.float64)  # (N, nv)
        >>> dyn.mass_matrix(q).squeeze().round(decimals=4).tolist()  # m r² + I + armature
        [0.6001, 0.6001]
        >>> bias = dyn.bias(q, torch.zeros_like(q))  # gravity: -m g r cos q
        >>> bias.squeeze(-1).round(decimals=4).tolist()
        [-9.81, -5.3004]
        >>> data = mujoco.MjData(model)
        >>> data.qpos[:] = 1.0
        >>> mujoco.mj_forward(model, data)
        >>> abs(float(bias[1, 0]) - data.qfrc_bias[0]) < 1e-12
        True
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        super().__init__()
        data = chain_from_model(model)
        self.nv = int(model.nv)
        self.joint_bodies = tuple(int(b) for b in data["joint_body"])
        f64 = torch.float64

        def buf(name: str, value) -> None:
            self.register_buffer(name, torch.as_tensor(value, dtype=f64).clone())

        axis, anchor, R0 = data["axis"], data["anchor"], data["fixed_R"]
        K = np.stack([_skew(a) for a in axis])
        # Local rotation R0 Rot(axis, q) = R0 + sin q (R0 K) + (1 - cos q) (R0 K^2);
        # the anchor offset R0 (r - Rot r) = -sin q (R0 K r) - (1 - cos q) (R0 K^2 r).
        # Constants are stored batch-last (a trailing batch dimension of 1).
        RK, RKK = R0 @ K, R0 @ K @ K
        buf("_R0", R0[..., None])
        buf("_RK", RK[..., None])
        buf("_RKK", RKK[..., None])
        buf("_p0", data["fixed_p"][..., None])
        buf("_pK", np.einsum("kij,kj->ki", RK, anchor)[..., None])
        buf("_pKK", np.einsum("kij,kj->ki", RKK, anchor)[..., None])
        buf("_axis", axis[..., None])
        buf("_anchor", anchor[..., None])
        buf("_mass", data["mass"][:, None, None])
        buf("_com", data["com"][..., None])
        buf("_inertia_com", data["inertia_com"][..., None])
        buf("_armature", np.diag(data["armature"])[..., None])
        buf("_base_acc", -data["gravity"][:, None])
        nv = self.nv
        buf("_prefix", np.tril(np.ones((nv, nv))))  # Σ_{j≤k}
        buf("_suffix", np.triu(np.ones((nv, nv))))  # Σ_{j≥k}
        buf("_before", np.tril(np.ones((nv, nv)), -1))  # Σ_{j<k}
        buf("_eye3", np.eye(3)[..., None])
        basis = [
            j
            for j in range(3)
            if np.array_equal(axis, np.tile(np.eye(3)[j], (self.nv, 1)))
        ]
        self._basis_axis = basis[0] if basis else None
        self._zero_anchors = not np.any(anchor)
        upper = np.triu(np.ones((self.nv, self.nv), dtype=bool))
        self.register_buffer("_upper", torch.as_tensor(upper[..., None]))

    _CONSTS = (
        "_R0 _RK _RKK _p0 _pK _pKK _axis _anchor _mass _com _inertia_com "
        "_armature _base_acc _prefix _suffix _before _eye3"
    ).split()

    def _consts(self, ref: torch.Tensor) -> dict[str, torch.Tensor]:
        if ref.dtype == self._R0.dtype and ref.device == self._R0.device:
            return {n: getattr(self, n) for n in self._CONSTS}
        return {
            n: getattr(self, n).to(dtype=ref.dtype, device=ref.device)
            for n in self._CONSTS
        }

    def _frames(self, qT: torch.Tensor, c: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Link frames from batch-last ``qT`` `(nv, B)`: ``R`` `(nv, 3, 3, B)`,
        ``p`` `(nv, 3, B)`."""
        s, co = torch.sin(qT), 1.0 - torch.cos(qT)
        s4, co4 = s[:, None, None], co[:, None, None]
        R_loc = c["_R0"] + s4 * c["_RK"] + co4 * c["_RKK"]
        p_loc = c["_p0"] - s[:, None] * c["_pK"] - co[:, None] * c["_pKK"]
        # Link 0's fixed pose already holds the pose of the welded base.
        R_par, p_par = R_loc[0], p_loc[0]
        Rs, ps = [R_par], [p_par]
        for k in range(1, self.nv):
            p_par = p_par + _matvec(R_par, p_loc[k])
            R_par = _matmul(R_par, R_loc[k])
            Rs.append(R_par)
            ps.append(p_par)
        return torch.stack(Rs, 0), torch.stack(ps, 0)

    def forward_kinematics(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World pose of every link frame.

        Args:
            q: `(..., nv)` joint angles.

        Returns:
            ``(R, p)``: rotations `(..., nv, 3, 3)` and origins `(..., nv, 3)`
            of the link frames (link ``k`` is the body of joint ``k``).
        """
        R, p = self._frames(_batch_last(q), self._consts(q))
        batch = q.shape[:-1]
        return _batch_first(R, batch), _batch_first(p, batch)

    def _spatial(self, qT: torch.Tensor, c: dict):
        """Joint motion subspaces and link inertias in world coordinates at the
        origin, batch-last, and the link frames ``(R, p)``."""
        R, p = self._frames(qT, c)
        # joint axes (nv, 3, B) and points on them; a shared basis axis and
        # anchors at the link origins (the Panda) are a column and the origins
        j = self._basis_axis
        z = R[:, :, j] if j is not None else _matvec(R, c["_axis"])
        o = p if self._zero_anchors else p + _matvec(R, c["_anchor"])
        v = _cross(o, z)  # linear part of the unit joint twist at the origin
        com = p + _matvec(R, c["_com"])
        m = c["_mass"]  # (nv, 1, 1)
        h = m * com  # first moments
        Ic = _matmul(_matmul(R, c["_inertia_com"]), R.transpose(1, 2))
        cc = _dot(com, com)[:, None, None]
        outer = com.unsqueeze(2) * com.unsqueeze(1)
        I_O = Ic + m.unsqueeze(-1) * (cc * c["_eye3"] - outer)
        return (z, v, m, h, I_O), (R, p)

    def _mass_matrix(self, z, v, m, h, I_O, c) -> torch.Tensor:
        """Batch-last ``M`` `(nv, nv, B)`."""
        mC, hC, IC = (
            _link_sum(c, "_suffix", m),
            _link_sum(c, "_suffix", h),
            _link_sum(c, "_suffix", I_O),
        )
        n = _matvec(IC, z) + _cross(hC, v)  # composite-body force of joint i's twist
        f = mC * v - _cross(hC, z)
        # P[j, i] = S_j . F_i
        P = torch.cat([z, v], 1).unsqueeze(1) * torch.cat([n, f], 1).unsqueeze(0)
        P = P.sum(2)
        return torch.where(self._upper, P, P.transpose(0, 1)) + c["_armature"]

    def _bias(self, z, v, m, h, I_O, qdT, c) -> torch.Tensor:
        """Batch-last ``C q' + G`` `(nv, B)`."""
        w_j, v_j = z * qdT[:, None], v * qdT[:, None]
        w = _link_sum(c, "_prefix", w_j)  # link angular velocities
        vo = _link_sum(c, "_prefix", v_j)  # link linear velocities at the origin
        # Spatial accelerations with q'' = 0: the base accelerates against gravity
        # and each joint twist moves with its link (d/dt S_j = V_j x S_j).
        alpha = _link_sum(c, "_prefix", _cross(w, w_j))
        acc = _link_sum(c, "_prefix", _cross(w, v_j) + _cross(vo, w_j)) + c["_base_acc"]
        n_mom = _matvec(I_O, w) + _cross(h, vo)
        f_mom = m * vo - _cross(h, w)
        n = _matvec(I_O, alpha) + _cross(h, acc) + _cross(w, n_mom) + _cross(vo, f_mom)
        f = m * acc - _cross(h, alpha) + _cross(w, f_mom)
        return _dot(z, _link_sum(c, "_suffix", n)) + _dot(v, _link_sum(c, "_suffix", f))

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Joint-space inertia ``M(q)``, armature included.

        Args:
            q: `(..., nv)` joint angles.

        Returns:
            `(..., nv, nv)`.
        """
        c = self._consts(q)
        sp, _ = self._spatial(_batch_last(q), c)
        return _batch_first(self._mass_matrix(*sp, c), q.shape[:-1])

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``C(q, q') q' + G(q)``, MuJoCo's ``qfrc_bias``.

        Args:
            q, qd: `(..., nv)` joint angles and velocities (broadcast).

        Returns:
            `(..., nv)`.
        """
        q, qd = torch.broadcast_tensors(q, qd)
        c = self._consts(q)
        sp, _ = self._spatial(_batch_last(q), c)
        return _batch_first(self._bias(*sp, _batch_last(qd), c), q.shape[:-1])

    def mass_matrix_and_bias(
        self, q: torch.Tensor, qd: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M(q), C(q, q') q' + G(q))`` sharing one kinematics pass.

        Returns:
            `(..., nv, nv)` and `(..., nv)`.
        """
        t = self.terms(q, qd)
        return t.mass_matrix, t.bias

    def terms(
        self,
        q: torch.Tensor,
        qd: torch.Tensor,
        site: tuple[int, torch.Tensor] | None = None,
        points: LinkPoints | None = None,
    ) -> DynamicsTerms:
        """``M``, ``C q' + G`` and, for ``site = (link, offset)``, the site's
        :class:`SiteTerms` (and for ``points`` those of every point, batched),
        all from one forward-kinematics pass.

        The site terms are analytic: with ``J_k = z_k × (p − o_k)`` (joint axis
        ``z_k`` through ``o_k``), ``∂J_j/∂q_k = z_k × J_j`` for ``k ≤ j`` and
        ``z_j × J_k`` for ``k > j``, so
        ``∂(J q')/∂q_k = z_k × Σ_{j≥k} J_j q'_j + (Σ_{j<k} z_j q'_j) × J_k``.

        Args:
            q, qd: `(..., nv)` joint angles and velocities (broadcast).
            site: the site's link index and its `(3,)` offset in that link's
                frame (e.g. ``SitePosition.link``, ``SitePosition.offset``).
            points: a :class:`LinkPoints` of this model: its ``K`` points'
                terms come batched over the points (no loop per point).

        Returns:
            :class:`DynamicsTerms` (``site``, ``points`` ``None`` when not
            asked for).
        """
        q, qd = torch.broadcast_tensors(q, qd)
        batch = q.shape[:-1]
        c = self._consts(q)
        qT, qdT = _batch_last(q), _batch_last(qd)
        sp, (R, p) = self._spatial(qT, c)
        M = _batch_first(self._mass_matrix(*sp, c), batch)
        bias = _batch_first(self._bias(*sp, qdT, c), batch)
        if site is None and points is None:
            return DynamicsTerms(M, bias, None)
        z, v = sp[0], sp[1]
        w_before = _link_sum(c, "_before", z * qdT[:, None])  # Σ_{j<k} z_j q'_j
        site_terms = point_terms = None
        if site is not None:
            link, offset = site
            site_terms = self._site_terms(z, v, R, p, qdT, w_before, c, link, offset)
            site_terms = SiteTerms(*(_batch_first(t, batch) for t in site_terms))
        if points is not None:
            ps, J, vs, dv_dq = self._point_terms(z, v, R, p, qdT, w_before, c, points)
            # (nv, K, 3, B) -> (..., K, nv, 3): a point's rows follow the joints
            J, dv_dq = J.transpose(0, 1), dv_dq.transpose(0, 1)
            point_terms = SiteTerms(
                *(_batch_first(t, batch) for t in (ps, J, vs, dv_dq))
            )
        return DynamicsTerms(M, bias, site_terms, point_terms)

    def _site_terms(self, z, v, R, p, qdT, w_before, c, link: int, offset):
        """One site's batch-last ``(p (3, B), J (nv, 3, B), v (3, B),
        dv_dq (nv, 3, B))``."""
        offset = offset.to(dtype=qdT.dtype, device=qdT.device)[:, None]
        ps = p[link] + _matvec(R[link], offset)  # (3, B)
        J = v + _cross(z, ps.unsqueeze(0))
        if link + 1 < self.nv:
            J = torch.cat([J[: link + 1], torch.zeros_like(J[link + 1 :])], 0)
        Jqd = J * qdT[:, None]
        after = _link_sum(c, "_suffix", Jqd)  # Σ_{j≥k} J_j q'_j
        dv_dq = _cross(z, after) + _cross(w_before, J)
        return ps, J, Jqd.sum(0), dv_dq

    def _point_terms(self, z, v, R, p, qdT, w_before, c, points: LinkPoints):
        """The ``K`` points' batch-last ``(p (K, 3, B), J (nv, K, 3, B),
        v (K, 3, B), dv_dq (nv, K, 3, B))``: the single-site formulas with a
        point dimension after the joints, so every step is one kernel for all
        points."""
        if points.nv != self.nv:
            raise ModelError(
                f"`points` were built for a model with {points.nv} joints, this "
                f"one has {self.nv}"
            )
        links = points.links.to(device=qdT.device)
        offsets = points.offsets.to(dtype=qdT.dtype, device=qdT.device)[..., None]
        ps = p.index_select(0, links) + _matvec(R.index_select(0, links), offsets)
        J = v.unsqueeze(1) + _cross(z.unsqueeze(1), ps.unsqueeze(0))  # (nv, K, 3, B)
        # rows of the joints after a point's link are zero
        J = torch.where(points.mask.to(device=qdT.device), J, 0.0)
        Jqd = J * qdT[:, None, None]
        after = _link_sum(c, "_suffix", Jqd)  # Σ_{j≥k} J_j q'_j, per point
        dv_dq = _cross(z.unsqueeze(1), after) + _cross(w_before.unsqueeze(1), J)
        return ps, J, Jqd.sum(0), dv_dq


class LinkPoints(nn.Module):
    """``K`` points fixed to the links of a serial hinge chain, for the batched
    point terms of :meth:`RigidBodyDynamics.terms`.

    A point is a site name, or ``(body, (x, y, z))``: an offset in the frame
    of that body (its name, or its id for a body without one). Bodies without a joint count as part of the link they are
    welded to.

    Args:
        model: a compiled MuJoCo model (see :class:`RigidBodyDynamics`).
        points: the point specifications, in order.

    Attributes:
        names: the points' names (the site name, or ``"body@x,y,z"``).
        links: `(K,)` int64 buffer, the link each point is fixed to.
        offsets: `(K, 3)` float64 buffer, each point in its link's frame.
        mask: `(nv, K, 1, 1)` bool buffer, joint ``j`` moves point ``k``.

    Raises:
        ModelError: an unknown site or body, a malformed specification, or a
            point on a body welded to the world (it never moves).

    Example:
        >>> import mujoco
        >>> from torchcbf.dynamics.rigid_body import LinkPoints
        >>> model = mujoco.MjModel.from_xml_string(
        ...     '<mujoco><worldbody><body name="arm"><joint axis="0 1 0"/>'
        ...     '<geom size="0.01" pos="0.5 0 0" mass="2"/><site name="tip" pos="0.5 0 0"/>'
        ...     '</body></worldbody></mujoco>')
        >>> pts = LinkPoints(model, ["tip", ("arm", (0.25, 0.0, 0.0))])
        >>> pts.names, pts.links.tolist(), pts.offsets.tolist()
        (('tip', 'arm@0.25,0,0'), [0, 0], [[0.5, 0.0, 0.0], [0.25, 0.0, 0.0]])
    """

    def __init__(self, model: mujoco.MjModel, points) -> None:
        super().__init__()
        data = chain_from_model(model)
        resolved = [_resolve_point(model, data, spec) for spec in points]
        self.nv = int(model.nv)
        self.names = tuple(r[0] for r in resolved)
        links = np.array([r[1] for r in resolved], dtype=np.int64)
        offsets = np.array([r[2] for r in resolved], dtype=np.float64).reshape(-1, 3)
        mask = np.arange(self.nv)[:, None] <= links[None, :]
        self.register_buffer("links", torch.as_tensor(links))
        self.register_buffer("offsets", torch.as_tensor(offsets))
        self.register_buffer("mask", torch.as_tensor(mask[..., None, None]))

    def __len__(self) -> int:
        return len(self.names)


def _resolve_point(
    model: mujoco.MjModel, data: dict, spec
) -> tuple[str, int, np.ndarray]:
    """``(name, link, offset in the link frame)`` of one point specification."""
    if isinstance(spec, str):
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, spec)
        if sid < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise ModelError(f"point {spec!r} is not a site of the model: {names}")
        name, body = spec, int(model.site_bodyid[sid])
        local = np.asarray(model.site_pos[sid], dtype=np.float64)
    else:
        try:
            body_name, offset = spec
            local = np.asarray(offset, dtype=np.float64).reshape(3)
        except (TypeError, ValueError) as e:
            raise ModelError(
                f"expected a point as a site name or (body name, (x, y, z)), got "
                f"{spec!r}"
            ) from e
        if isinstance(body_name, (int, np.integer)):  # a body without a name
            body = int(body_name) if 0 <= int(body_name) < model.nbody else -1
        else:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, str(body_name))
        if body < 0:
            names = [model.body(i).name for i in range(model.nbody)]
            raise ModelError(
                f"point body {body_name!r} is not a body of the model: {names}"
            )
        name = f"{body_name}@" + ",".join(f"{x:g}" for x in local)
    link = int(data["body_link"][body])
    if link < 0:
        raise ModelError(
            f"point {name!r} is on body {_body_name(model, body)!r}, which is welded "
            "to the world: it never moves"
        )
    offset = data["body_R"][body] @ local + data["body_p"][body]
    return name, link, offset


class SitePosition(nn.Module):
    """World position ``p(q)`` of a site fixed to a link of a serial hinge chain.

    Link ``k`` moves by the homogeneous transform ``T_k(q_k) = C_k + sin q_k S_k +
    (1 - cos q_k) K_k`` (constant matrices from the model), so
    ``p = T_0 ⋯ T_L r`` with ``r`` the site in its link's frame. The product is
    taken as a balanced tree of batched 4x4 products (``⌈log₂(L+2)⌉`` matmuls), so
    autograd, also to second order, sees a few dozen nodes instead of the per-link
    loop of a general kinematics library.

    Args:
        model: a compiled MuJoCo model (see :class:`RigidBodyDynamics`).
        site: name of the site.

    Raises:
        ModelError: ``site`` is not a site of ``model``, or the chain is not a
            serial hinge chain.
    """

    def __init__(self, model: mujoco.MjModel, site: str) -> None:
        super().__init__()
        names = [model.site(i).name for i in range(model.nsite)]
        if site not in names:
            raise ModelError(f"`site` {site!r} is not a site of the model: {names}")
        data = chain_from_model(model)
        sid = names.index(site)
        body = int(model.site_bodyid[sid])
        link = int(data["body_link"][body])
        if link < 0:
            raise ModelError(
                f"`site` {site!r} is on a body welded to the world: it never moves"
            )
        R_b, p_b = data["body_R"][body], data["body_p"][body]
        r = R_b @ np.asarray(model.site_pos[sid], dtype=np.float64) + p_b
        self.site = site
        self.nv = int(model.nv)
        self.link = link  # the link the site is fixed to
        self.n_links = link + 1  # joints that move the site
        self.register_buffer("offset", torch.as_tensor(r, dtype=torch.float64))
        # slots 0..link: the joints; slot link+1: the site offset; then identities
        n_slots = 1 << max(1, int(np.ceil(np.log2(self.n_links + 1))))
        C = np.tile(np.eye(4), (n_slots, 1, 1))
        SK = np.zeros((n_slots, 2, 4, 4))
        axis = data["axis"] / np.linalg.norm(data["axis"], axis=-1, keepdims=True)
        for k in range(self.n_links):
            R0, K = data["fixed_R"][k], _skew(axis[k])
            anchor = data["anchor"][k]
            C[k, :3, :3], C[k, :3, 3] = R0, data["fixed_p"][k]
            SK[k, 0, :3, :3], SK[k, 0, :3, 3] = R0 @ K, -(R0 @ K @ anchor)
            SK[k, 1, :3, :3] = R0 @ K @ K
            SK[k, 1, :3, 3] = -(R0 @ K @ K @ anchor)
        C[self.n_links, :3, 3] = r
        self.n_slots = n_slots
        self.register_buffer("_C", torch.as_tensor(C, dtype=torch.float64))
        self.register_buffer("_S", torch.as_tensor(SK[:, 0], dtype=torch.float64))
        self.register_buffer("_K", torch.as_tensor(SK[:, 1], dtype=torch.float64))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """``p(q)``: `(..., nv)` -> `(..., 3)`, differentiable to any order."""
        C, S, K = self._C, self._S, self._K
        if C.dtype != q.dtype or C.device != q.device:
            C, S, K = (t.to(dtype=q.dtype, device=q.device) for t in (C, S, K))
        # padded slots have q = 0, so their sin and 1 - cos vanish
        pad = (0, self.n_slots - self.n_links)
        qp = torch.nn.functional.pad(q[..., : self.n_links], pad)[..., None, None]
        T = C + torch.sin(qp) * S + (1.0 - torch.cos(qp)) * K
        while T.shape[-3] > 2:
            a, b = T.unflatten(-3, (-1, 2)).unbind(-3)
            T = a @ b
        a, b = T.unbind(-3)
        return (a[..., :3, :] @ b[..., :, 3:]).squeeze(-1)
