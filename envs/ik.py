"""Inverse kinematics of the arm for the turner tip: damped least squares on a scratch ``MjData``.

``solve(physics, target_tip_pos, target_tip_orientation_or_None, q_init) -> q`` never touches the live
simulation state: it copies ``physics.data`` into a cached scratch ``MjData`` and iterates

    dq = J^T (J J^T + lambda^2 I)^-1 e,     q <- clip(q + dq, joint limits)

with ``e`` the tip position error (and, when an orientation is given, ``rot_weight`` times the rotation
error as an axis-angle vector), ``J`` the matching rows of the site Jacobian restricted to the 7 arm DoFs.
A small pull towards ``q_init`` (``nullspace_gain``) keeps the redundant DoF near the start posture.
"""

from __future__ import annotations

import mujoco
import numpy as np


def _scratch(physics) -> mujoco.MjData:
    d = getattr(physics, "_ik_data", None)
    if d is None:
        d = mujoco.MjData(physics.model.ptr)
        physics._ik_data = d
    return d


def _site_id(physics, site: str) -> int:
    return mujoco.mj_name2id(physics.model.ptr, mujoco.mjtObj.mjOBJ_SITE, site)


def _as_quat(rot) -> np.ndarray:
    rot = np.asarray(rot, float)
    if rot.shape == (4,):
        return rot / np.linalg.norm(rot)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.reshape(9))
    return q


def fk(physics, q, site: str = "turner_tip") -> tuple[np.ndarray, np.ndarray]:
    """Tip position and 3x3 orientation for arm joint angles ``q`` (scratch data; live state untouched)."""
    m = physics.model.ptr
    d = _scratch(physics)
    d.qpos[:] = physics.data.qpos
    d.qpos[physics.arm_qadr] = q
    mujoco.mj_kinematics(m, d)
    sid = _site_id(physics, site)
    return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()


def solve(physics, target_tip_pos, target_tip_orientation=None, q_init=None, *, site: str = "turner_tip",
          iters: int = 60, damping: float = 0.03, rot_weight: float = 0.25, max_step: float = 0.2,
          tol: float = 5e-4, nullspace_gain: float = 0.02, return_info: bool = False):
    """Joint angles (7,) that put the turner tip at ``target_tip_pos`` (world, m), optionally with the tip
    frame at ``target_tip_orientation`` (3x3 matrix or wxyz quaternion).  ``q_init`` defaults to the
    current arm angles.  With ``return_info`` also returns ``{"pos_err": m, "rot_err": rad, "iters": n}``."""
    m = physics.model.ptr
    d = _scratch(physics)
    d.qpos[:] = physics.data.qpos
    q = physics.arm_qpos() if q_init is None else np.asarray(q_init, float).copy()
    q0 = q.copy()
    lo, hi = physics.arm_range[:, 0], physics.arm_range[:, 1]
    dofs = physics.arm_dofs
    sid = _site_id(physics, site)
    target = np.asarray(target_tip_pos, float)
    tq = None if target_tip_orientation is None else _as_quat(target_tip_orientation)
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    cur_q = np.zeros(4)
    err_r = np.zeros(3)
    pos_err = rot_err = np.inf
    n_iter = 0
    for _ in range(iters):
        n_iter += 1
        d.qpos[physics.arm_qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        e_p = target - d.site_xpos[sid]
        pos_err = float(np.linalg.norm(e_p))
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        if tq is not None:
            mujoco.mju_mat2Quat(cur_q, d.site_xmat[sid])
            mujoco.mju_subQuat(err_r, tq, cur_q)  # rotation (in the current frame) from current to target
            err_w = d.site_xmat[sid].reshape(3, 3) @ err_r
            rot_err = float(np.linalg.norm(err_r))
            e = np.concatenate([e_p, rot_weight * err_w])
            J = np.vstack([jacp[:, dofs], rot_weight * jacr[:, dofs]])
        else:
            rot_err = 0.0
            e = e_p
            J = jacp[:, dofs]
        if pos_err < tol and rot_err < 20 * tol:
            break
        JJt = J @ J.T + damping**2 * np.eye(J.shape[0])
        dq = J.T @ np.linalg.solve(JJt, e)
        # null-space pull towards the start posture
        N = np.eye(7) - np.linalg.pinv(J) @ J
        dq += N @ (nullspace_gain * (q0 - q))
        nrm = np.linalg.norm(dq)
        if nrm > max_step:
            dq *= max_step / nrm
        q = np.clip(q + dq, lo, hi)
    if return_info:
        return q, {"pos_err": pos_err, "rot_err": rot_err, "iters": n_iter}
    return q
