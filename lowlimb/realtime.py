"""Scalar fast paths for the real-time step (pure-Python float arithmetic).

For 3-vectors, numpy's per-call overhead (~1 µs) dwarfs the arithmetic, so the per-frame
landmark → coordinate → closed-chain configuration chain is written here with Python
floats.  It computes exactly what :mod:`lowlimb.kinematics` and :func:`lowlimb.model.closure_q`
compute (tests compare them to 1e-12); nothing here is a different model.
"""

from __future__ import annotations

import math

import numpy as np

from . import fourbar as fbk
from .kinematics import frame_offsets
from .landmarks import LANDMARKS
from .urdf import ligament_frame_rotation

__all__ = ["FastChain", "KneeClosure", "knee_solve_fast"]

_IDX = {n: i for i, n in enumerate(LANDMARKS)}


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _mid(a, b):
    return (0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2]))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(a):
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return (a[0] / n, a[1] / n, a[2] / n)


def _scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def _frame(primary, secondary, order):
    """Columns (x, y, z) of frame_from_axes(primary, secondary, order) as tuples."""
    e_i = _unit(primary)
    d = _dot(secondary, e_i)
    e_j = _unit((secondary[0] - d * e_i[0], secondary[1] - d * e_i[1], secondary[2] - d * e_i[2]))
    if order == "zx":  # z = e_i, x = e_j, y = z × x
        return (e_j, _cross(e_i, e_j), e_i)
    if order == "yz":  # y = e_i, z = e_j, x = y × z
        return (_cross(e_i, e_j), e_i, e_j)
    if order == "xz":  # x = e_i, z = e_j, y = z × x
        return (e_i, _cross(e_j, e_i), e_j)
    raise ValueError(order)  # pragma: no cover


def _mat(cols):
    """Row-major 3×3 from columns."""
    return ((cols[0][0], cols[1][0], cols[2][0]), (cols[0][1], cols[1][1], cols[2][1]), (cols[0][2], cols[1][2], cols[2][2]))


def _mm(A, B):
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = B
    return ((a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21, a00 * b02 + a01 * b12 + a02 * b22),
            (a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21, a10 * b02 + a11 * b12 + a12 * b22),
            (a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21, a20 * b02 + a21 * b12 + a22 * b22))


def _tr(A):
    return ((A[0][0], A[1][0], A[2][0]), (A[0][1], A[1][1], A[2][1]), (A[0][2], A[1][2], A[2][2]))


def _mtm(A, B):
    """Aᵀ B."""
    return _mm(_tr(A), B)


def _mv(A, v):
    return (A[0][0] * v[0] + A[0][1] * v[1] + A[0][2] * v[2], A[1][0] * v[0] + A[1][1] * v[1] + A[1][2] * v[2],
            A[2][0] * v[0] + A[2][1] * v[1] + A[2][2] * v[2])


def _mtv(A, v):
    return (A[0][0] * v[0] + A[1][0] * v[1] + A[2][0] * v[2], A[0][1] * v[0] + A[1][1] * v[1] + A[2][1] * v[2],
            A[0][2] * v[0] + A[1][2] * v[1] + A[2][2] * v[2])


def _t(M):
    return tuple(tuple(float(x) for x in row) for row in np.asarray(M))


def _v(v):
    return tuple(float(x) for x in np.asarray(v))


def _quat(R):
    """(x, y, z, w) of a rotation matrix (row-major tuples), Shepperd's method."""
    tr = R[0][0] + R[1][1] + R[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        return ((R[2][1] - R[1][2]) / s, (R[0][2] - R[2][0]) / s, (R[1][0] - R[0][1]) / s, 0.25 * s)
    if R[0][0] > R[1][1] and R[0][0] > R[2][2]:
        s = math.sqrt(1.0 + R[0][0] - R[1][1] - R[2][2]) * 2
        return (0.25 * s, (R[0][1] + R[1][0]) / s, (R[0][2] + R[2][0]) / s, (R[2][1] - R[1][2]) / s)
    if R[1][1] > R[2][2]:
        s = math.sqrt(1.0 + R[1][1] - R[0][0] - R[2][2]) * 2
        return ((R[0][1] + R[1][0]) / s, 0.25 * s, (R[1][2] + R[2][1]) / s, (R[0][2] - R[2][0]) / s)
    s = math.sqrt(1.0 + R[2][2] - R[0][0] - R[1][1]) * 2
    return ((R[0][2] + R[2][0]) / s, (R[1][2] + R[2][1]) / s, 0.25 * s, (R[1][0] - R[0][1]) / s)


class KneeClosure:
    """The knee loops closed analytically for a flexion φ, in Python floats: the four-bar
    by circle intersection (the branch through p(0) = 0), the patella by the ligament-length
    circle (the branch of the reference pose), the ligament swing angles by pointing the
    ligament rod at the patellar apex."""

    def __init__(self, subject, lig_rot: np.ndarray, patella_branch: int):
        knee = subject.knee
        self.K = _t(knee.femur_M_plane.rotation)
        self.Kp = _v(knee.femur_M_plane.translation_m)
        self.ref_R = _t(knee.plane_M_tibia_ref.rotation)
        self.ref_p = _v(knee.plane_M_tibia_ref.translation_m)
        four = knee.fourbar
        self.af = _v(four.acl_femur_m)
        self.pf = _v(four.pcl_femur_m)
        self.at = _v(four.acl_tibia_m)
        self.pt = _v(four.pcl_tibia_m)
        self.la2 = (self.at[0] - self.af[0]) ** 2 + (self.at[1] - self.af[1]) ** 2
        self.lp2 = (self.pt[0] - self.pf[0]) ** 2 + (self.pt[1] - self.pf[1]) ** 2
        self.ua0 = (self.at[0] - self.af[0], self.at[1] - self.af[1])
        self.up0 = (self.pt[0] - self.pf[0], self.pt[1] - self.pf[1])
        self.branch = 1.0
        p_plus = self.coupler(0.0)
        self.branch = 1.0 if p_plus is not None and math.hypot(*p_plus) < 1e-9 else -1.0
        self.pf_pt = _v(knee.patella_point_femur_m)
        u = _v(knee.patella_axis_femur)
        apex0 = _v(knee.femur_M_patella_ref.act(knee.ligament_patella_m))
        r = _sub(apex0, self.pf_pt)
        rp = _scale(u, _dot(r, u))
        self.r_perp = _sub(r, rp)
        self.w = _cross(u, self.r_perp)
        self.c_par = (self.pf_pt[0] + rp[0], self.pf_pt[1] + rp[1], self.pf_pt[2] + rp[2])
        self.rr = _dot(self.r_perp, self.r_perp)
        self.L2 = knee.ligament_length_m ** 2
        self.lig_t = _v(knee.ligament_tibia_m)
        self.pat_branch = float(patella_branch)
        self.lig_R = _t(lig_rot)

    def coupler(self, phi):
        """Coupler origin p(φ) in K (2-tuple), or None where the four-bar cannot assemble."""
        c, s = math.cos(phi), math.sin(phi)
        at, pt, af, pf = self.at, self.pt, self.af, self.pf
        c1 = (af[0] - (c * at[0] - s * at[1]), af[1] - (s * at[0] + c * at[1]))
        c2 = (pf[0] - (c * pt[0] - s * pt[1]), pf[1] - (s * pt[0] + c * pt[1]))
        d = (c2[0] - c1[0], c2[1] - c1[1])
        D2 = d[0] * d[0] + d[1] * d[1]
        D = math.sqrt(D2)
        a = (self.la2 - self.lp2 + D2) / (2 * D)
        h2 = self.la2 - a * a
        if h2 < 0:
            return None
        h = math.sqrt(h2) * self.branch
        return (c1[0] + (a * d[0] - h * d[1]) / D, c1[1] + (a * d[1] + h * d[0]) / D)

    def solve(self, phi):
        """(θ_ACL, θ_PCL, θ_patella, swing1, swing2) in rad, or None (cannot assemble)."""
        p = self.coupler(phi)
        if p is None:
            return None
        c, s_ = math.cos(phi), math.sin(phi)
        at, pt = self.at, self.pt
        ua = (p[0] + c * at[0] - s_ * at[1] - self.af[0], p[1] + s_ * at[0] + c * at[1] - self.af[1])
        up = (p[0] + c * pt[0] - s_ * pt[1] - self.pf[0], p[1] + s_ * pt[0] + c * pt[1] - self.pf[1])
        th_a = math.atan2(self.ua0[0] * ua[1] - self.ua0[1] * ua[0], self.ua0[0] * ua[0] + self.ua0[1] * ua[1])
        th_p = math.atan2(self.up0[0] * up[1] - self.up0[1] * up[0], self.up0[0] * up[0] + self.up0[1] * up[1])
        Rz = ((c, -s_, 0.0), (s_, c, 0.0), (0.0, 0.0, 1.0))
        pk = _mv(Rz, self.ref_p)
        pk = (pk[0] + p[0], pk[1] + p[1], pk[2])
        R_ft = _mm(self.K, _mm(Rz, self.ref_R))
        p_ft = _mv(self.K, pk)
        p_ft = (p_ft[0] + self.Kp[0], p_ft[1] + self.Kp[1], p_ft[2] + self.Kp[2])
        tt = _mv(R_ft, self.lig_t)
        tt = (tt[0] + p_ft[0], tt[1] + p_ft[1], tt[2] + p_ft[2])
        d = _sub(self.c_par, tt)
        A = 2.0 * _dot(d, self.r_perp)
        B = 2.0 * _dot(d, self.w)
        C = self.L2 - _dot(d, d) - self.rr
        rho = math.hypot(A, B)
        if rho < 1e-15 or abs(C) > rho:
            return None
        th = math.atan2(B, A) + self.pat_branch * math.acos(C / rho)
        th = math.atan2(math.sin(th), math.cos(th))
        ct, st = math.cos(th), math.sin(th)
        apex = (self.c_par[0] + ct * self.r_perp[0] + st * self.w[0], self.c_par[1] + ct * self.r_perp[1] + st * self.w[1],
                self.c_par[2] + ct * self.r_perp[2] + st * self.w[2])
        dt = _sub(_mtv(R_ft, _sub(apex, p_ft)), self.lig_t)
        dl = _unit(_mtv(self.lig_R, dt))
        return th_a, th_p, th, math.atan2(dl[1], dl[0]), -math.asin(max(-1.0, min(1.0, dl[2])))


class FastChain:
    """Landmarks → (y, pelvis pose, q) for one frame, in Python floats.

    ``solve`` returns None when the four-bar or the patella cannot assemble at the
    measured flexion (the caller reports ``closure_failed``).
    """

    def __init__(self, model):
        subj = model.subject
        self.model = model
        self.s = subj.side_sign
        off = frame_offsets(subj)
        self.off = {k: (_t(v.rotation), _v(v.translation_m)) for k, v in off.items()}
        self.hjc = _v(off["pelvis"].act(subj.hjc_in_pelvis_m))
        self._ident = {k: bool(np.abs(v.rotation - np.eye(3)).max() < 1e-15 and np.abs(v.translation_m).max() < 1e-15)
                       for k, v in off.items()}
        knee = subj.knee
        self.K = _t(knee.femur_M_plane.rotation)
        self._refT = _t(knee.plane_M_tibia_ref.rotation.T)
        F0 = subj.ankle.tibia_M_foot_ref.rotation
        self.F0 = _t(F0)
        self.a_loc = _v(F0.T @ subj.ankle.axis_tibia)
        self.closure = model.knee_closure
        # for knee_solve_fast
        self.af, self.pf, self.at, self.pt = self.closure.af, self.closure.pf, self.closure.at, self.closure.pt
        iq = model.iq
        self.iq = {k: int(v) for k, v in iq.items()}
        self.q = np.array(model.pin_model.referenceConfigurations["neutral"] if False else np.zeros(model.nq))
        if model.floating:
            self.q[6] = 1.0

    def _coupler(self, phi):
        return self.closure.coupler(phi)

    def solve(self, L):
        """``L``: 16 landmark triples (lists) in LANDMARKS order.  Returns (y, q) or None."""
        s = self.s
        g = lambda n: L[_IDX[n]]  # noqa: E731
        mid_asis = _mid(g("ASIS_ipsi"), g("ASIS_contra"))
        mid_psis = _mid(g("PSIS_ipsi"), g("PSIS_contra"))
        pel = _mat(_frame(_scale(_sub(g("ASIS_ipsi"), g("ASIS_contra")), s), _sub(mid_asis, mid_psis), "zx"))
        hjc = _mv(pel, self.hjc)
        hjc = (hjc[0] + mid_asis[0], hjc[1] + mid_asis[1], hjc[2] + mid_asis[2])
        fem = _mat(_frame(_sub(hjc, _mid(g("FE_lat"), g("FE_med"))), _scale(_sub(g("FE_lat"), g("FE_med")), s), "yz"))
        mid_te = _mid(g("TE_lat"), g("TE_med"))
        tib = _mat(_frame(_sub(mid_te, _mid(g("MAL_lat"), g("MAL_med"))), _scale(_sub(g("TE_lat"), g("TE_med")), s), "yz"))
        foot = _mat(_frame(_sub(g("MT2"), g("HEEL")), _scale(_sub(g("MT5"), g("MT1")), s), "xz"))
        # model segment frames = landmark frames · offsets
        oR, op = self.off["pelvis"]
        pelR = _mm(pel, oR)
        pelp = _mv(pel, op)
        pelp = (pelp[0] + mid_asis[0], pelp[1] + mid_asis[1], pelp[2] + mid_asis[2])
        femR = fem if self._ident["femur"] else _mm(fem, self.off["femur"][0])
        tibR = tib if self._ident["tibia"] else _mm(tib, self.off["tibia"][0])
        footR = foot if self._ident["foot"] else _mm(foot, self.off["foot"][0])
        # hip: pelvis_R_femur = Rz Rx Ry
        R = _mtm(pelR, femR)
        beta = math.asin(max(-1.0, min(1.0, R[2][1])))
        alpha = math.atan2(-R[0][1], R[1][1])
        gamma = math.atan2(-R[2][0], R[2][2])
        # knee: Kᵀ (femur_R_tibia) refᵀ = Rz(φ)
        A_ = _mm(femR, self.K)       # world axes of K
        B_ = _mm(tibR, self._refT)   # world axes of the coupler frame
        m00 = A_[0][0] * B_[0][0] + A_[1][0] * B_[1][0] + A_[2][0] * B_[2][0]
        m01 = A_[0][0] * B_[0][1] + A_[1][0] * B_[1][1] + A_[2][0] * B_[2][1]
        m10 = A_[0][1] * B_[0][0] + A_[1][1] * B_[1][0] + A_[2][1] * B_[2][0]
        m11 = A_[0][1] * B_[0][1] + A_[1][1] * B_[1][1] + A_[2][1] * B_[2][1]
        phi = math.atan2(m10 - m01, m00 + m11)
        # ankle
        Q = _mtm(_mm(tibR, self.F0), footR)
        a = self.a_loc
        wv = (Q[2][1] - Q[1][2], Q[0][2] - Q[2][0], Q[1][0] - Q[0][1])
        tr = Q[0][0] + Q[1][1] + Q[2][2]
        aQa = _dot(a, _mv(Q, a))
        theta = math.atan2(_dot(wv, a), tr - aQa)
        y = (alpha, s * beta, s * gamma, phi, theta)
        q = self._closure(phi)
        if q is None:
            return y, None
        q[self.iq["hip_flexion"]] = y[0]
        q[self.iq["hip_adduction"]] = y[1]
        q[self.iq["hip_rotation"]] = y[2]
        q[self.iq["ankle"]] = y[4]
        if self.model.floating:
            q[0], q[1], q[2] = pelp
            q[3], q[4], q[5], q[6] = _quat(pelR)
        return y, q

    def _closure(self, phi):
        sol = self.closure.solve(phi)
        if sol is None:
            return None
        th_a, th_p, th, sw1, sw2 = sol
        q = self.q
        iq = self.iq
        q[iq["knee_acl_femur"]] = th_a
        q[iq["knee_acl_tibia"]] = phi - th_a
        q[iq["knee_pcl_femur"]] = th_p
        q[iq["patella_hinge"]] = th
        q[iq["ligament_swing1"]] = sw1
        q[iq["ligament_swing2"]] = sw2
        return q


def knee_solve_fast(chain: FastChain, phi: float, p, force, moment, normal):
    """Scalar :func:`lowlimb.knee.solve_knee` (same equations): returns
    (acl, pcl, contact, moment_residual_about_icr, admissible)."""
    c, s = math.cos(phi), math.sin(phi)
    # femoral attachments in the coupler frame: Rᵀ (x − p)
    def back(x):
        dx, dy = x[0] - p[0], x[1] - p[1]
        return (c * dx + s * dy, -s * dx + c * dy)

    af = back(chain.af)
    pf = back(chain.pf)
    at, pt = chain.at, chain.pt
    ua = (af[0] - at[0], af[1] - at[1])
    na = math.hypot(*ua)
    ua = (ua[0] / na, ua[1] / na)
    up = (pf[0] - pt[0], pf[1] - pt[1])
    npp = math.hypot(*up)
    up = (up[0] / npp, up[1] / npp)
    # ICR: at + σ ua = pt + r up
    det = -ua[0] * up[1] + up[0] * ua[1]
    rx, ry = pt[0] - at[0], pt[1] - at[1]
    sig = (-rx * up[1] + up[0] * ry) / det
    icr = (at[0] + sig * ua[0], at[1] + sig * ua[1])
    m_icr = moment[2] - (icr[0] * force[1] - icr[1] * force[0])
    fx, fy = -force[0], -force[1]
    nx, ny = normal
    for which, u in ((0, ua), (1, up)):
        dd = u[0] * ny - nx * u[1]
        t = (fx * ny - nx * fy) / dd
        n_ = (u[0] * fy - fx * u[1]) / dd
        if t >= -1e-9 and n_ >= -1e-9:
            t, n_ = max(t, 0.0), max(n_, 0.0)
            return (t, 0.0, n_, m_icr, True) if which == 0 else (0.0, t, n_, m_icr, True)
    dd = ua[0] * ny - nx * ua[1]
    t = (fx * ny - nx * fy) / dd
    n_ = (ua[0] * fy - fx * ua[1]) / dd
    if t >= 0:
        return (t, 0.0, max(n_, 0.0), m_icr, False)
    dd = up[0] * ny - nx * up[1]
    t = (fx * ny - nx * fy) / dd
    n_ = (up[0] * fy - fx * up[1]) / dd
    return (0.0, max(t, 0.0), max(n_, 0.0), m_icr, False)
