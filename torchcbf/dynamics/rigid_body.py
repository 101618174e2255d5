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


def _chain_from_model(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Read the serial hinge chain of ``model`` and lump jointless bodies.

    Returns numpy arrays (float64) describing each link ``k`` (the body of
    hinge ``k`` plus every jointless body welded to it): its fixed pose in the
    parent link at ``q_k = 0`` (``R0``, ``p0``), joint axis and anchor in the
    link frame, mass, COM and inertia about the COM in link axes, armature
    and gravity. Link 0's "parent link" is the world: its fixed pose passes
    through any bodies welded to the world.
    """
    if model.nq != model.nv:
        raise ModelError(
            f"expected a chain of hinge joints (nq == nv), got nq={model.nq}, "
            f"nv={model.nv}"
        )
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    for j in range(model.njnt):
        jtype = int(model.jnt_type[j])
        if jtype != hinge:
            raise ModelError(
                f"joint {model.joint(j).name or j!r} is a "
                f"{_JOINT_TYPE_NAMES.get(jtype, jtype)} joint; only hinge joints "
                "are supported"
            )
    nv = model.nv
    if nv == 0:
        raise ModelError("the model has no joints")
    if not np.array_equal(model.jnt_dofadr, np.arange(nv)):
        raise ModelError("expected joint k to own degree of freedom k")

    # link[b]: index of the link body b is welded to (-1: the world);
    # pose[b]: pose of body b's frame in that link's frame (at q = 0 for the
    # jointed body itself, i.e. before its own joint rotation).
    link = np.full(model.nbody, -1, dtype=int)
    pose_R = [np.eye(3)] * model.nbody
    pose_p = [np.zeros(3)] * model.nbody
    joint_body = np.full(nv, -1, dtype=int)
    fixed_R = np.zeros((nv, 3, 3))
    fixed_p = np.zeros((nv, 3))
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        local_R = _quat_to_mat(model.body_quat[b])
        local_p = np.asarray(model.body_pos[b], dtype=np.float64)
        R = pose_R[parent] @ local_R
        p = pose_R[parent] @ local_p + pose_p[parent]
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
            raise ModelError(
                f"joint {model.joint(k).name or k!r} does not continue a serial chain "
                f"(its parent link is {link[parent]}, expected {k - 1})"
            )
        joint_body[k] = b
        fixed_R[k], fixed_p[k] = R, p
        link[b], pose_R[b], pose_p[b] = k, np.eye(3), np.zeros(3)

    # Lump every body's inertia into its link (bodies welded to the world are
    # part of the fixed base and never enter the joint-space dynamics).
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

    gravity = np.asarray(model.opt.gravity, dtype=np.float64).copy()
    if model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
        gravity[:] = 0.0
    axis = np.asarray(model.jnt_axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    return {
        "fixed_R": fixed_R,
        "fixed_p": fixed_p,
        "axis": axis,
        "anchor": np.asarray(model.jnt_pos, dtype=np.float64),
        "mass": mass,
        "com": com,
        "inertia_com": inertia_com,
        "armature": np.asarray(model.dof_armature, dtype=np.float64),
        "gravity": gravity,
        "joint_body": joint_body,
        "body_link": link,
        "body_R": np.stack(pose_R),
        "body_p": np.stack(pose_p),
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
    """``M(q)``, ``C(q, q') q' + G(q)`` and a site's kinematics from one pass."""

    mass_matrix: torch.Tensor
    bias: torch.Tensor
    site: SiteTerms | None


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def _suffix_sum(x: torch.Tensor, dim: int) -> torch.Tensor:
    return x.flip(dim).cumsum(dim).flip(dim)


def _matvec(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (A @ v.unsqueeze(-1)).squeeze(-1)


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
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        super().__init__()
        data = _chain_from_model(model)
        self.nv = int(model.nv)
        self.joint_bodies = tuple(int(b) for b in data["joint_body"])
        f64 = torch.float64

        def buf(name: str, value) -> None:
            self.register_buffer(name, torch.as_tensor(value, dtype=f64).clone())

        axis, anchor, R0 = data["axis"], data["anchor"], data["fixed_R"]
        K = np.stack([_skew(a) for a in axis])
        # Local rotation R0 Rot(axis, q) = R0 + sin q (R0 K) + (1 - cos q) (R0 K^2);
        # the anchor offset R0 (r - Rot r) = -sin q (R0 K r) - (1 - cos q) (R0 K^2 r).
        RK, RKK = R0 @ K, R0 @ K @ K
        buf("_R0", R0)
        buf("_RK", RK)
        buf("_RKK", RKK)
        buf("_p0", data["fixed_p"])
        buf("_pK", np.einsum("kij,kj->ki", RK, anchor))
        buf("_pKK", np.einsum("kij,kj->ki", RKK, anchor))
        buf("_axis", axis)
        buf("_anchor", anchor)
        buf("_mass", data["mass"])
        buf("_com", data["com"])
        buf("_inertia_com", data["inertia_com"])
        buf("_armature", np.diag(data["armature"]))
        buf("_base_acc", -data["gravity"])
        basis = [
            j
            for j in range(3)
            if np.array_equal(axis, np.tile(np.eye(3)[j], (self.nv, 1)))
        ]
        self._basis_axis = basis[0] if basis else None
        self._zero_anchors = not np.any(anchor)
        upper = np.triu(np.ones((self.nv, self.nv), dtype=bool))
        self.register_buffer("_upper", torch.as_tensor(upper))

    def _consts(self, ref: torch.Tensor) -> dict[str, torch.Tensor]:
        names = (
            "_R0 _RK _RKK _p0 _pK _pKK _axis _anchor _mass _com _inertia_com "
            "_armature _base_acc"
        ).split()
        if ref.dtype == self._R0.dtype and ref.device == self._R0.device:
            return {n: getattr(self, n) for n in names}
        return {
            n: getattr(self, n).to(dtype=ref.dtype, device=ref.device) for n in names
        }

    def forward_kinematics(
        self, q: torch.Tensor, *, _consts: dict | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """World pose of every link frame.

        Args:
            q: `(..., nv)` joint angles.

        Returns:
            ``(R, p)``: rotations `(..., nv, 3, 3)` and origins `(..., nv, 3)`
            of the link frames (link ``k`` is the body of joint ``k``).
        """
        c = self._consts(q) if _consts is None else _consts
        s, co = torch.sin(q), 1.0 - torch.cos(q)
        s4, co4 = s[..., None, None], co[..., None, None]
        R_loc = c["_R0"] + s4 * c["_RK"] + co4 * c["_RKK"]  # (..., nv, 3, 3)
        p_loc = c["_p0"] - s[..., None] * c["_pK"] - co[..., None] * c["_pKK"]
        # Link 0's fixed pose already holds the pose of the welded base.
        R_par, p_par = R_loc[..., 0, :, :], p_loc[..., 0, :]
        Rs, ps = [R_par], [p_par]
        for k in range(1, self.nv):
            p_par = p_par + _matvec(R_par, p_loc[..., k, :])
            R_par = R_par @ R_loc[..., k, :, :]
            Rs.append(R_par)
            ps.append(p_par)
        batch = q.shape[:-1]
        R = torch.stack([r.expand(*batch, 3, 3) for r in Rs], dim=-3)
        p = torch.stack([x.expand(*batch, 3) for x in ps], dim=-2)
        return R, p

    def _spatial(self, q: torch.Tensor, c: dict, frames: bool = False):
        """Joint motion subspaces and link inertias, world coordinates at the origin
        (and the link frames ``R``, ``p`` when ``frames``)."""
        R, p = self.forward_kinematics(q, _consts=c)
        # joint axes (..., nv, 3) and points on them; a shared basis axis and
        # anchors at the link origins (the Panda) are a column and the origins
        j = self._basis_axis
        z = R[..., :, j] if j is not None else _matvec(R, c["_axis"])
        o = p if self._zero_anchors else p + _matvec(R, c["_anchor"])
        v = _cross(o, z)  # linear part of the unit joint twist at the origin
        com = p + _matvec(R, c["_com"])
        m = c["_mass"]
        h = m[:, None] * com  # first moments
        Ic = R @ c["_inertia_com"] @ R.transpose(-1, -2)
        cc = (com * com).sum(-1)[..., None, None]
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        I_O = Ic + m[:, None, None] * (cc * eye - com.unsqueeze(-1) * com.unsqueeze(-2))
        if frames:
            return (z, v, m, h, I_O), (R, p)
        return z, v, m, h, I_O

    def _mass_matrix(self, z, v, m, h, I_O, c) -> torch.Tensor:
        mC = _suffix_sum(m, 0)
        hC = _suffix_sum(h, -2)
        IC = _suffix_sum(I_O, -3)
        n = _matvec(IC, z) + _cross(hC, v)  # composite-body force of joint i's twist
        f = mC[:, None] * v - _cross(hC, z)
        P = z @ n.transpose(-1, -2) + v @ f.transpose(-1, -2)  # P[j, i] = S_j . F_i
        return torch.where(self._upper, P, P.transpose(-1, -2)) + c["_armature"]

    def _bias(self, z, v, m, h, I_O, qd, c) -> torch.Tensor:
        w_j, v_j = z * qd[..., None], v * qd[..., None]
        w = w_j.cumsum(-2)  # link angular velocities
        vo = v_j.cumsum(-2)  # link linear velocities at the origin
        # Spatial accelerations with q'' = 0: the base accelerates against gravity
        # and each joint twist moves with its link (d/dt S_j = V_j x S_j).
        alpha = _cross(w, w_j).cumsum(-2)
        acc = (_cross(w, v_j) + _cross(vo, w_j)).cumsum(-2) + c["_base_acc"]
        mm = m[:, None]
        n_mom = _matvec(I_O, w) + _cross(h, vo)
        f_mom = mm * vo - _cross(h, w)
        n = _matvec(I_O, alpha) + _cross(h, acc) + _cross(w, n_mom) + _cross(vo, f_mom)
        f = mm * acc - _cross(h, alpha) + _cross(w, f_mom)
        N, F = _suffix_sum(n, -2), _suffix_sum(f, -2)
        return (z * N).sum(-1) + (v * F).sum(-1)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Joint-space inertia ``M(q)``, armature included.

        Args:
            q: `(..., nv)` joint angles.

        Returns:
            `(..., nv, nv)`.
        """
        c = self._consts(q)
        z, v, m, h, I_O = self._spatial(q, c)
        return self._mass_matrix(z, v, m, h, I_O, c)

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``C(q, q') q' + G(q)``, MuJoCo's ``qfrc_bias``.

        Args:
            q, qd: `(..., nv)` joint angles and velocities (broadcast).

        Returns:
            `(..., nv)`.
        """
        q, qd = torch.broadcast_tensors(q, qd)
        c = self._consts(q)
        z, v, m, h, I_O = self._spatial(q, c)
        return self._bias(z, v, m, h, I_O, qd, c)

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
    ) -> DynamicsTerms:
        """``M``, ``C q' + G`` and, for ``site = (link, offset)``, the site's
        :class:`SiteTerms`, all from one forward-kinematics pass.

        The site terms are analytic: with ``J_k = z_k × (p − o_k)`` (joint axis
        ``z_k`` through ``o_k``), ``∂J_j/∂q_k = z_k × J_j`` for ``k ≤ j`` and
        ``z_j × J_k`` for ``k > j``, so
        ``∂(J q')/∂q_k = z_k × Σ_{j≥k} J_j q'_j + (Σ_{j<k} z_j q'_j) × J_k``.

        Args:
            q, qd: `(..., nv)` joint angles and velocities (broadcast).
            site: the site's link index and its `(3,)` offset in that link's
                frame (e.g. ``SitePosition.link``, ``SitePosition.offset``).

        Returns:
            :class:`DynamicsTerms` (``site`` ``None`` when not asked for).
        """
        q, qd = torch.broadcast_tensors(q, qd)
        c = self._consts(q)
        sp, (R, p) = self._spatial(q, c, frames=True)
        M = self._mass_matrix(*sp, c)
        bias = self._bias(*sp, qd, c)
        if site is None:
            return DynamicsTerms(M, bias, None)
        link, offset = site
        z, v = sp[0], sp[1]
        offset = offset.to(dtype=q.dtype, device=q.device)
        ps = p[..., link, :] + _matvec(R[..., link, :, :], offset)
        J = v + _cross(z, ps.unsqueeze(-2).expand_as(z))
        if link + 1 < self.nv:
            J = torch.cat(
                [J[..., : link + 1, :], torch.zeros_like(J[..., link + 1 :, :])], -2
            )
        Jqd = J * qd[..., None]
        vs = Jqd.sum(-2)
        after = vs.unsqueeze(-2) - (Jqd.cumsum(-2) - Jqd)  # Σ_{j≥k} J_j q'_j
        zqd = z * qd[..., None]
        w_before = zqd.cumsum(-2) - zqd  # Σ_{j<k} z_j q'_j
        dv_dq = _cross(z, after) + _cross(w_before, J)
        return DynamicsTerms(M, bias, SiteTerms(ps, J, vs, dv_dq))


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
        data = _chain_from_model(model)
        sid = names.index(site)
        body = int(model.site_bodyid[sid])
        link = int(data["body_link"][body])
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
