"""Planar kinematics and synthesis of the crossed four-bar knee (paper §2.1).

The knee is modelled as a planar crossed four-bar linkage (O'Connor et al. 1989;
Farhat et al. 2010): the femur is the ground link, the tibia the coupler, and the
anterior and posterior cruciate ligaments (ACL, PCL) are the two crossed links.  This
module is pure 2-D geometry; it knows nothing of Pinocchio.

Conventions
-----------
* Everything lives in the *knee plane frame* K, a 2-D frame fixed on the femur.
* The coupler (tibia) frame coincides with K at the reference pose ``phi = 0`` (full
  extension), so tibial attachments are given by their K coordinates at ``phi = 0``.
* The coupler pose at flexion ``phi`` is ``(R(phi), p(phi))``: a point with coupler
  coordinates ``c`` is at ``R(phi) @ c + p(phi)`` in K, where ``R(phi)`` is the rotation
  by ``+phi`` (counter-clockwise in K) and ``p(0) = 0``.
* The ACL runs from ``acl_femur`` (K) to ``acl_tibia`` (coupler); the PCL from
  ``pcl_femur`` to ``pcl_tibia``.  Link lengths are the ``phi = 0`` distances.
* The input is the coupler angle ``phi`` itself (the model's independent knee
  coordinate).  For each ``phi``, ``p`` is a circle–circle intersection; the branch is
  the one continuous with ``p(0) = 0``, fixed by the sign of ``cross(ACL, PCL)`` at
  ``phi = 0``: on that branch ``cross(ACL, PCL)`` keeps its sign and vanishes only
  where the two circles touch, at a limit of the assembly range.

Every function taking ``phi`` is vectorised: ``phi`` may be a scalar or any array of
shape ``S``; outputs have shape ``S`` followed by the geometric axes.

Synthesis follows Cabrera, Simon & Prado (2002), *Optimal synthesis of mechanisms with
genetic algorithms*, Mech. Mach. Theory 37:1165: an evolutionary global search of the
attachment coordinates (here scipy's differential evolution) minimising the coupler
point's path error, with penalties for linkages that do not assemble, followed by a
local polish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import differential_evolution, least_squares

from lowlimb.errors import InputError, ModelError

__all__ = [
    "MIN_LENGTH_M",
    "PARAMETER_NAMES",
    "FourBar",
    "FourBarBounds",
    "SynthesisResult",
    "assembles",
    "is_crossed",
    "coupler_pose",
    "coupler_velocity",
    "crank_angles",
    "crank_angle_derivatives",
    "icr",
    "transform_point",
    "fit_rms",
    "synthesize",
]

#: Shortest admissible link (ACL, PCL, femoral and tibial links), m.
MIN_LENGTH_M: float = 1e-3

#: Order of the 8 attachment coordinates in :meth:`FourBar.to_vector` and in
#: :attr:`FourBarBounds.lower_m` / :attr:`FourBarBounds.upper_m`.
PARAMETER_NAMES: tuple[str, ...] = (
    "acl_femur_x",
    "acl_femur_y",
    "pcl_femur_x",
    "pcl_femur_y",
    "acl_tibia_x",
    "acl_tibia_y",
    "pcl_tibia_x",
    "pcl_tibia_y",
)

_ATTACHMENTS: tuple[str, ...] = ("acl_femur_m", "pcl_femur_m", "acl_tibia_m", "pcl_tibia_m")

#: Default range over which a synthesised linkage must assemble and stay crossed, rad.
_DEFAULT_CHECK_RANGE_RAD: tuple[float, float] = (0.0, float(np.deg2rad(120.0)))



#: The global search stops when its population's costs spread less than this, m; the
#: polish takes it from there.
_DE_ATOL_M: float = 1e-5

#: Floor of the squared distance between the closure-circle centres, m^2: keeps the
#: kernel division-free of warnings; a floored distance never assembles.
_D2_FLOOR_M2: float = 1e-30


def _point(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """Return ``value`` as a read-only finite (2,) float array, or raise."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a (2,) array of floats in m, got {value!r}") from e
    if arr.shape != (2,):
        raise ModelError(
            f"{name} must have shape (2,) (x, y in the knee plane, m), got shape {arr.shape}; "
            "pass the 2-D knee-plane coordinates only"
        )
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} must be finite, got {arr.tolist()}; check the anatomy input")
    arr.setflags(write=False)
    return arr


def _cplx(v: NDArray[np.float64]) -> complex:
    return complex(float(v[0]), float(v[1]))


# ---------------------------------------------------------------------------------------
# Kernel.  Points of the plane are complex numbers (x + iy), so R(phi) @ c is E * c with
# E = exp(i phi) and the +90° rotation J is multiplication by i.  The kernel takes raw
# numbers, validates nothing, and is shared by the public functions and the synthesis
# cost, so both solve the very same equations.
# ---------------------------------------------------------------------------------------


def _close(
    g: complex, tib: complex, la2: float, lb2: float, sigma: float, E: Any
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Solve the loop closure for the ACL vector (a circle–circle intersection).

    With ``u_a = p + E at - af`` and ``u_b = p + E bt - bf`` (the link vectors), the
    closure is ``|u_a| = l_acl``, ``|u_b| = l_pcl`` and ``u_a - u_b = D`` where
    ``D = g - E tib`` (``g = bf - af`` the femoral link, ``tib = bt - at`` the tibial
    link), so ``u_a = D (k + i sigma mm)`` with ``k = (l_a^2 - l_b^2 + d^2) / (2 d^2)``,
    ``mm = h / d``, ``h^2 = l_a^2 - k^2 d^2``.  ``sigma`` (the sign of
    ``cross(u_a, u_b)`` at phi = 0) selects the branch through ``p(0) = 0``.

    Returns ``(D, d2, k, mm, h2, ua)``; where the circles do not meet (``h2 < 0``),
    ``mm = 0`` (the tangent approximation, finite).
    """
    D = g - E * tib
    d2 = np.maximum(np.square(np.abs(D)), _D2_FLOOR_M2)
    k = (la2 - lb2 + d2) / (2.0 * d2)
    h2 = la2 - k * k * d2
    mm = np.sqrt(np.maximum(h2, 0.0) / d2)
    ua = D * (k + (1j * sigma) * mm)
    return D, d2, k, mm, h2, ua


def _crossing(
    g: complex, D: Any, d2: Any, k: Any, mm: Any, sigma: float
) -> tuple[Any, Any, Any]:
    """Numerators and common denominator of the link-line intersection parameters.

    ``af + s u_a = bf + t u_b`` gives ``s = cross(g, u_b) / cross(u_a, u_b)`` and
    ``t = cross(g, u_a) / cross(u_a, u_b)``.  All three are multiplied by ``sigma`` so
    the denominator ``sd = d^2 mm >= 0``; the links cross (segments properly
    intersect) iff ``0 < ns < sd`` and ``0 < nt < sd``, which also implies assembly.
    Returns ``(ns, nt, sd)``, m^2.
    """
    q = g.conjugate() * D
    sd = d2 * mm
    nt = sigma * (q.imag * k) + q.real * mm
    ns = nt - sigma * q.imag
    return ns, nt, sd


@dataclass(frozen=True, eq=False)
class FourBar:
    """A crossed four-bar knee, defined by its four attachments at full extension.

    Parameters
    ----------
    acl_femur_m : (2,) float, m
        ACL femoral attachment, K coordinates.
    pcl_femur_m : (2,) float, m
        PCL femoral attachment, K coordinates.
    acl_tibia_m : (2,) float, m
        ACL tibial attachment, coupler coordinates (= K coordinates at ``phi = 0``).
    pcl_tibia_m : (2,) float, m
        PCL tibial attachment, coupler coordinates (= K coordinates at ``phi = 0``).

    Raises
    ------
    ModelError
        If an attachment is not a finite (2,) array, a link (ACL, PCL, femoral or tibial)
        is not longer than :data:`MIN_LENGTH_M`, or the ACL and PCL segments do not
        properly intersect at ``phi = 0``.
    TypeError
        If an attachment cannot be converted to floats.

    Notes
    -----
    Arrays are stored read-only.  Instances compare by identity (``eq=False``); compare
    :meth:`to_vector` to test for equal geometry.
    """

    acl_femur_m: NDArray[np.float64]
    pcl_femur_m: NDArray[np.float64]
    acl_tibia_m: NDArray[np.float64]
    pcl_tibia_m: NDArray[np.float64]
    # Complex copies for the kernel and the branch sign, derived in __post_init__.
    _consts: tuple[complex, complex, complex, complex, float] = field(
        init=False, repr=False
    )

    def __post_init__(self) -> None:
        for name in _ATTACHMENTS:
            object.__setattr__(self, name, _point(getattr(self, name), name))
        lengths = {
            "ACL": self.acl_length_m,
            "PCL": self.pcl_length_m,
            "femoral link": self.femoral_link_m,
            "tibial link": self.tibial_link_m,
        }
        for name, length in lengths.items():
            if not length > MIN_LENGTH_M:
                raise ModelError(
                    f"the {name} must be longer than {MIN_LENGTH_M * 1e3:g} mm, got "
                    f"{length * 1e3:.4g} mm; check that its two attachments are distinct points "
                    "(coordinates in metres)"
                )
        af, bf = _cplx(self.acl_femur_m), _cplx(self.pcl_femur_m)
        at, bt = _cplx(self.acl_tibia_m), _cplx(self.pcl_tibia_m)
        ua, ub, g = at - af, bt - bf, bf - af
        det = (ua.conjugate() * ub).imag
        s = (g.conjugate() * ub).imag / det if det != 0.0 else math.inf
        t = (g.conjugate() * ua).imag / det if det != 0.0 else math.inf
        if not (0.0 < s < 1.0 and 0.0 < t < 1.0):
            raise ModelError(
                "the ACL and PCL must cross at phi = 0 (their segments must properly "
                f"intersect), but their lines meet at s = {s:.4g} along the ACL and "
                f"t = {t:.4g} along the PCL (both must be in (0, 1)); swap the two tibial "
                "attachments if this is an open four-bar, or check the attachment names"
            )
        object.__setattr__(self, "_consts", (af, bf, at, bt, 1.0 if det > 0.0 else -1.0))

    @property
    def acl_length_m(self) -> float:
        """ACL length (femoral to tibial attachment at ``phi = 0``), m."""
        return float(np.hypot(*(self.acl_tibia_m - self.acl_femur_m)))

    @property
    def pcl_length_m(self) -> float:
        """PCL length (femoral to tibial attachment at ``phi = 0``), m."""
        return float(np.hypot(*(self.pcl_tibia_m - self.pcl_femur_m)))

    @property
    def femoral_link_m(self) -> float:
        """Distance between the two femoral attachments (the ground link), m."""
        return float(np.hypot(*(self.pcl_femur_m - self.acl_femur_m)))

    @property
    def tibial_link_m(self) -> float:
        """Distance between the two tibial attachments (the coupler link), m."""
        return float(np.hypot(*(self.pcl_tibia_m - self.acl_tibia_m)))

    def to_vector(self) -> NDArray[np.float64]:
        """Return the attachment coordinates, (8,) float, m, in :data:`PARAMETER_NAMES` order."""
        return np.concatenate([getattr(self, name) for name in _ATTACHMENTS])

    @classmethod
    def from_vector(cls, x_m: ArrayLike) -> FourBar:
        """Build a linkage from 8 coordinates, m, in :data:`PARAMETER_NAMES` order.

        Raises
        ------
        ModelError
            If ``x_m`` does not have shape (8,), or the linkage is invalid.
        """
        x = np.asarray(x_m, dtype=float)
        if x.shape != (8,):
            raise ModelError(
                f"a four-bar vector must have shape (8,) ({', '.join(PARAMETER_NAMES)}), "
                f"got shape {x.shape}"
            )
        return cls(x[0:2], x[2:4], x[4:6], x[6:8])


@dataclass(frozen=True)
class _State:
    """Kernel output at each phi (complex arrays of shape S)."""

    phi: NDArray[np.float64]
    E: Any  # exp(i phi)
    p: Any  # coupler origin, K
    ua: Any  # ACL vector, femoral -> tibial attachment, K
    ub: Any  # PCL vector
    ns: Any  # sigma-scaled crossing numerators / denominator (see _crossing), m^2
    nt: Any
    sd: Any
    h2: Any  # squared half chord, m^2; < 0 where the linkage cannot assemble
    d2: Any  # squared distance of the closure-circle centres, m^2


def _as_phi(phi: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(phi, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = arr.ravel()[np.flatnonzero(~np.isfinite(arr.ravel()))[0]]
        raise InputError(f"phi must be finite (rad), got {bad}; drop or interpolate the gap")
    return arr


def _state(fb: FourBar, phi: ArrayLike) -> _State:
    if not isinstance(fb, FourBar):
        raise TypeError(f"fb must be a FourBar, got {type(fb).__name__}")
    arr = _as_phi(phi)
    af, bf, at, bt, sigma = fb._consts
    g = bf - af
    la2, lb2 = abs(at - af) ** 2, abs(bt - bf) ** 2
    E = np.exp(1j * arr)
    D, d2, k, mm, h2, ua = _close(g, bt - at, la2, lb2, sigma, E)
    ns, nt, sd = _crossing(g, D, d2, k, mm, sigma)
    return _State(
        phi=arr, E=E, p=af - E * at + ua, ua=ua, ub=ua - D, ns=ns, nt=nt, sd=sd, h2=h2, d2=d2
    )


def _first(mask: NDArray[np.bool_], phi: NDArray[np.float64]) -> tuple[int, float]:
    i = int(np.flatnonzero(np.ravel(mask))[0])
    return i, float(np.ravel(phi)[i])


def _assembled_state(fb: FourBar, phi: ArrayLike, *, regular: bool = False) -> _State:
    """Solve, and raise ModelError at the first phi where the linkage does not assemble.

    With ``regular`` (derivatives and ICR), a tangent assembly also fails: there the
    links are parallel (``cross(u_a, u_b) = sigma d^2 mm = 0``), the ICR is at infinity
    and the velocity is undefined.
    """
    st = _state(fb, phi)
    bad = np.asarray(~(st.sd > 0.0) if regular else st.h2 < 0.0)
    if bad.any():
        i, at_phi = _first(bad, st.phi)
        d = math.sqrt(float(np.ravel(st.d2)[i]))
        la, lb = fb.acl_length_m, fb.pcl_length_m
        tangent = " (or only touch, leaving the links parallel)" if regular else ""
        raise ModelError(
            f"the four-bar cannot assemble at phi = {at_phi:.6g} rad "
            f"({math.degrees(at_phi):.4g} deg): the ACL and PCL closure circles do not "
            f"meet{tangent} (centre distance {d * 1e3:.4g} mm, need "
            f"{abs(la - lb) * 1e3:.4g} mm <= d <= {(la + lb) * 1e3:.4g} mm); restrict the "
            "flexion range to where assembles(fb, phi) is True (coupler_pose(..., "
            "check=False) returns a finite approximation elsewhere)"
        )
    return st


def _stack(z: Any) -> NDArray[np.float64]:
    z = np.asarray(z)
    return np.stack([z.real, z.imag], axis=-1)


def _velocity(fb: FourBar, st: _State) -> Any:
    """dp/dphi (complex) by implicit differentiation of the two closure equations.

    Differentiating ``|u|^2 = l^2`` with ``u = p + R c_t - c_f`` and ``R' = J R`` gives
    ``u . (p' + J R c_t) = 0`` for each link, i.e. ``u . p' = cross(u, R c_t)``: a 2x2
    linear system in ``p'`` of determinant ``cross(u_a, u_b) = sigma sd`` (> 0 after
    :func:`_assembled_state` with ``regular``).
    """
    _, _, at, bt, sigma = fb._consts
    ua, ub = st.ua, st.ub
    ra = (ua.conjugate() * (st.E * at)).imag
    rb = (ub.conjugate() * (st.E * bt)).imag
    det = sigma * st.sd
    vx = (ra * ub.imag - ua.imag * rb) / det
    vy = (ua.real * rb - ra * ub.real) / det
    return vx + 1j * vy


# ---------------------------------------------------------------------------------------
# Public kinematics
# ---------------------------------------------------------------------------------------


def assembles(fb: FourBar, phi: ArrayLike) -> NDArray[np.bool_]:
    """Tell where the linkage can assemble.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad
        Coupler (tibia-to-femur) rotation.

    Returns
    -------
    S bool
        True where the two closure circles intersect.  The test is pointwise: it does
        not tell whether an assembling ``phi`` is reachable from ``phi = 0`` without
        passing through one that is not.

    Raises
    ------
    InputError
        If ``phi`` is not finite.
    """
    return np.asarray(_state(fb, phi).h2 >= 0.0)


def is_crossed(fb: FourBar, phi: ArrayLike) -> NDArray[np.bool_]:
    """Tell where the linkage assembles with its ACL and PCL segments crossing.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad

    Returns
    -------
    S bool
        True where the two link segments properly intersect (which implies assembly).

    Raises
    ------
    InputError
        If ``phi`` is not finite.
    """
    st = _state(fb, phi)
    return np.asarray((st.ns > 0.0) & (st.ns < st.sd) & (st.nt > 0.0) & (st.nt < st.sd))


def coupler_pose(
    fb: FourBar, phi: ArrayLike, *, check: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pose of the coupler (tibia) frame in K at flexion ``phi``.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad
        Coupler rotation relative to the femur (``phi = 0`` at full extension).
    check : bool, optional
        If True (default), raise where the linkage cannot assemble.  If False, never
        raise: where it cannot assemble, ``p`` holds the finite tangent-circle
        approximation; mask it with :func:`assembles`.

    Returns
    -------
    R : S + (2, 2) float
        Rotation by ``phi``, coupler to K.
    p : S + (2,) float, m
        Position of the coupler origin in K; ``p(0) = 0``.

    Raises
    ------
    ModelError
        If ``check`` and the linkage cannot assemble somewhere; the message names the
        first failing ``phi`` (in C order).
    InputError
        If ``phi`` is not finite.
    """
    st = _assembled_state(fb, phi) if check else _state(fb, phi)
    c, s = st.E.real, st.E.imag
    R = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)
    return R, _stack(st.p)


def coupler_velocity(fb: FourBar, phi: ArrayLike) -> NDArray[np.float64]:
    """Derivative of the coupler origin's position with respect to ``phi``.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad

    Returns
    -------
    S + (2,) float, m/rad
        ``dp/dphi``, from implicit differentiation of the closure equations
        ``u . (p' + J R c_t) = 0`` (``u`` a link vector, ``c_t`` its tibial attachment,
        ``J`` the +90° rotation).  A coupler point ``c`` moves at ``p' + J R c``.

    Raises
    ------
    ModelError
        If the linkage cannot assemble somewhere, or its links are parallel.
    InputError
        If ``phi`` is not finite.
    """
    st = _assembled_state(fb, phi, regular=True)
    return _stack(_velocity(fb, st))


def crank_angles(
    fb: FourBar, phi: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rotation of each cruciate link relative to its direction at ``phi = 0``.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad

    Returns
    -------
    theta_acl : S float, rad
        Counter-clockwise rotation in K of the ACL (femoral to tibial attachment), in
        (-pi, pi].  The tibial joint angle of the ACL chain (tibia relative to the ACL)
        is ``phi - theta_acl``.
    theta_pcl : S float, rad
        Same for the PCL.

    Raises
    ------
    ModelError
        If the linkage cannot assemble somewhere.
    InputError
        If ``phi`` is not finite.
    """
    st = _assembled_state(fb, phi)
    af, bf, at, bt, _ = fb._consts
    theta_a = np.angle(st.ua * (at - af).conjugate())
    theta_b = np.angle(st.ub * (bt - bf).conjugate())
    return np.asarray(theta_a, dtype=float), np.asarray(theta_b, dtype=float)


def crank_angle_derivatives(
    fb: FourBar, phi: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Derivatives of :func:`crank_angles` with respect to ``phi``.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad

    Returns
    -------
    dtheta_acl : S float, rad/rad
        ``cross(u, u') / |u|^2`` with ``u`` the ACL vector and ``u' = p' + J R c_t``.
    dtheta_pcl : S float, rad/rad
        Same for the PCL.

    Raises
    ------
    ModelError
        If the linkage cannot assemble somewhere, or its links are parallel.
    InputError
        If ``phi`` is not finite.
    """
    st = _assembled_state(fb, phi, regular=True)
    _, _, at, bt, _ = fb._consts
    v = _velocity(fb, st)
    dua = v + 1j * (st.E * at)
    dub = v + 1j * (st.E * bt)
    return (
        np.asarray((st.ua.conjugate() * dua).imag / fb.acl_length_m**2, dtype=float),
        np.asarray((st.ub.conjugate() * dub).imag / fb.pcl_length_m**2, dtype=float),
    )


def icr(fb: FourBar, phi: ArrayLike) -> NDArray[np.float64]:
    """Instantaneous centre of rotation of the tibia relative to the femur.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad

    Returns
    -------
    S + (2,) float, m
        Intersection of the ACL and PCL lines, K coordinates (Aronhold–Kennedy: it is
        the velocity pole, the coupler point whose velocity is zero).

    Raises
    ------
    ModelError
        If the linkage cannot assemble somewhere, or its links are parallel.
    InputError
        If ``phi`` is not finite.
    """
    st = _assembled_state(fb, phi, regular=True)
    af = fb._consts[0]
    return _stack(af + (st.ns / st.sd) * st.ua)


def transform_point(fb: FourBar, phi: ArrayLike, c_m: ArrayLike) -> NDArray[np.float64]:
    """Position in K of a tibial point at flexion ``phi``.

    Parameters
    ----------
    fb : FourBar
    phi : S float, rad
    c_m : (..., 2) float, m
        Coupler coordinates (= K coordinates at ``phi = 0``); the leading shape must
        broadcast with ``S`` (use ``phi[:, None]`` for n points at each of k angles).

    Returns
    -------
    broadcast(S, ...) + (2,) float, m
        ``R(phi) @ c + p(phi)``.

    Raises
    ------
    ModelError
        If ``c_m``'s last axis is not 2, or the linkage cannot assemble somewhere.
    InputError
        If ``phi`` is not finite.
    """
    c = np.asarray(c_m, dtype=float)
    if c.ndim == 0 or c.shape[-1] != 2:
        raise ModelError(
            f"c_m must have shape (..., 2) (coupler x, y in m), got shape {c.shape}"
        )
    st = _assembled_state(fb, phi)
    return _stack(st.E * (c[..., 0] + 1j * c[..., 1]) + st.p)


def fit_rms(
    fb: FourBar, phi_rad: ArrayLike, target_m: ArrayLike, coupler_point_m: ArrayLike
) -> float:
    """RMS distance between a coupler point's path and target positions.

    Parameters
    ----------
    fb : FourBar
    phi_rad : (m,) float, rad
    target_m : (m, 2) float, m
        Target positions of the coupler point, K coordinates.
    coupler_point_m : (2,) float, m
        The coupler point, coupler coordinates.

    Returns
    -------
    float, m
        ``sqrt(mean_i |R(phi_i) c + p(phi_i) - target_i|^2)``.

    Raises
    ------
    ModelError
        If the linkage cannot assemble at some ``phi``.
    InputError
        If the shapes do not match or the inputs are not finite.
    """
    phi, target, c = _synthesis_inputs(phi_rad, target_m, coupler_point_m)
    err = transform_point(fb, phi, c) - target
    return float(np.sqrt(np.mean(np.sum(err * err, axis=-1))))


# ---------------------------------------------------------------------------------------
# Synthesis
# ---------------------------------------------------------------------------------------


def _interval(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"{name} must be ((x_lo, x_hi), (y_lo, y_hi)) in m, got {value!r}"
        ) from e
    if arr.shape != (2, 2):
        raise ModelError(
            f"{name} must have shape (2, 2), ((x_lo, x_hi), (y_lo, y_hi)) in m, got shape "
            f"{arr.shape}"
        )
    for axis, (lo, hi) in zip("xy", arr):
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ModelError(
                f"{name} {axis} bounds must be finite with lo < hi, got lo = {lo} m, "
                f"hi = {hi} m; give each coordinate a non-empty (lo, hi) interval"
            )
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class FourBarBounds:
    """Search box of the four attachments for :func:`synthesize`.

    Parameters
    ----------
    acl_femur_m, pcl_femur_m, acl_tibia_m, pcl_tibia_m : (2, 2) float, m
        ``((x_lo, x_hi), (y_lo, y_hi))`` of each attachment (K coordinates; tibial ones
        at ``phi = 0``).

    Raises
    ------
    ModelError
        If a box is not (2, 2), not finite, or has ``lo >= hi``.
    TypeError
        If a box cannot be converted to floats.
    """

    acl_femur_m: NDArray[np.float64]
    pcl_femur_m: NDArray[np.float64]
    acl_tibia_m: NDArray[np.float64]
    pcl_tibia_m: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in _ATTACHMENTS:
            object.__setattr__(self, name, _interval(getattr(self, name), name))

    @classmethod
    def around(cls, fb: FourBar, half_width_m: float) -> FourBarBounds:
        """A square box of half-width ``half_width_m`` (m, > 0) about each attachment.

        Raises
        ------
        ModelError
            If ``half_width_m`` is not a finite positive number.
        """
        h = float(half_width_m)
        if not (math.isfinite(h) and h > 0.0):
            raise ModelError(
                f"half_width_m must be > 0 (m), got {half_width_m!r}; give the search box a "
                "size, e.g. 0.01 for +-10 mm"
            )
        return cls(
            **{
                name: np.stack([getattr(fb, name) - h, getattr(fb, name) + h], axis=-1)
                for name in _ATTACHMENTS
            }
        )

    @property
    def lower_m(self) -> NDArray[np.float64]:
        """(8,) float, m: lower bounds in :data:`PARAMETER_NAMES` order."""
        return np.concatenate([getattr(self, n)[:, 0] for n in _ATTACHMENTS])

    @property
    def upper_m(self) -> NDArray[np.float64]:
        """(8,) float, m: upper bounds in :data:`PARAMETER_NAMES` order."""
        return np.concatenate([getattr(self, n)[:, 1] for n in _ATTACHMENTS])

    def contains(self, fb: FourBar) -> bool:
        """Whether every attachment of ``fb`` lies in the box (bounds included)."""
        x = fb.to_vector()
        return bool(np.all((self.lower_m <= x) & (x <= self.upper_m)))


@dataclass(frozen=True, eq=False)
class SynthesisResult:
    """Outcome of :func:`synthesize`.

    Attributes
    ----------
    fourbar : FourBar
        The synthesised linkage: crossed and assembling over the check range.
    rms_m : float, m
        RMS path error of the coupler point over the targets.
    max_error_m : float, m
        Largest path error over the targets.
    n_evaluations : int
        Cost evaluations, global search and polish together.
    success : bool
        Whether the global search met its tolerance (and the polish, if run, ended on
        a convergence criterion).
    message : str
        What the optimisers reported.
    """

    fourbar: FourBar
    rms_m: float
    max_error_m: float
    n_evaluations: int
    success: bool
    message: str


def _synthesis_inputs(
    phi_rad: ArrayLike, target_m: ArrayLike, coupler_point_m: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    phi = np.asarray(phi_rad, dtype=float)
    target = np.asarray(target_m, dtype=float)
    c = np.asarray(coupler_point_m, dtype=float)
    if phi.ndim != 1 or phi.size == 0:
        raise InputError(f"phi_rad must have shape (m,) with m >= 1, got shape {phi.shape}")
    if target.shape != (phi.size, 2):
        raise InputError(
            f"target_m must have shape (m, 2) = ({phi.size}, 2) to match phi_rad, got shape "
            f"{target.shape}"
        )
    if c.shape != (2,):
        raise InputError(
            f"coupler_point_m must have shape (2,) (coupler x, y in m), got shape {c.shape}"
        )
    for name, arr in (("phi_rad", phi), ("target_m", target), ("coupler_point_m", c)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name} must be finite; drop or interpolate the missing samples")
    return phi, target, c


class _Problem:
    """The synthesis cost: one vectorised kernel pass over the data and check angles.

    A linkage is *feasible* when every link is longer than :data:`MIN_LENGTH_M` and
    the links properly cross (hence assemble) at every data and check angle.  The cost
    is the RMS path error (m) of a feasible linkage, and ``infeasible_cost_m`` plus a
    dimensionless constraint violation otherwise, so the global search is steered back
    into the feasible set.  ``infeasible_cost_m`` must exceed any feasible RMS.
    """

    def __init__(
        self,
        phi: NDArray,
        target: NDArray,
        c: NDArray,
        check_phi: NDArray,
        infeasible_cost_m: float,
    ) -> None:
        self.m = phi.size
        self.E = np.exp(1j * np.concatenate([phi, check_phi]))
        self.E_data = self.E[: self.m]
        # R(phi) c - target: fixed, since the coupler rotation is imposed.
        target_c = target[:, 0] + 1j * target[:, 1]
        self.rc_minus_target = self.E_data * complex(c[0], c[1]) - target_c
        self.infeasible_cost_m = float(infeasible_cost_m)
        self.n_evaluations = 0

    def _evaluate(self, x: NDArray) -> tuple[Any, float]:
        """Return the path errors (complex, m) and the constraint violation (0: feasible)."""
        self.n_evaluations += 1
        af, bf = complex(x[0], x[1]), complex(x[2], x[3])
        at, bt = complex(x[4], x[5]), complex(x[6], x[7])
        ua0, ub0, g, tib = at - af, bt - bf, bf - af, bt - at
        la2 = ua0.real * ua0.real + ua0.imag * ua0.imag
        lb2 = ub0.real * ub0.real + ub0.imag * ub0.imag
        sigma = 1.0 if (ua0.conjugate() * ub0).imag >= 0.0 else -1.0
        D, d2, k, mm, _, ua = _close(g, tib, la2, lb2, sigma, self.E)
        err = ua[: self.m] - self.E_data * at + (self.rc_minus_target + af)
        ns, nt, sd = _crossing(g, D, d2, k, mm, sigma)
        a = nt * (sd - nt)  # > 0 iff 0 < t < 1 (and the linkage assembles)
        b = ns * (sd - ns)
        min2 = MIN_LENGTH_M * MIN_LENGTH_M
        short = sum(max(min2 - v, 0.0) for v in (la2, lb2, abs(g) ** 2, abs(tib) ** 2))
        if a.min() > 0.0 and b.min() > 0.0 and short == 0.0:
            return err, 0.0
        scale = max(la2, min2) ** 2
        violation = (
            float(np.maximum(-a, 0.0).sum() + np.maximum(-b, 0.0).sum()) / scale
            + short / min2
        )
        return err, max(violation, np.finfo(float).eps)

    def cost(self, x: NDArray) -> float:
        err, violation = self._evaluate(x)
        if violation > 0.0:
            return self.infeasible_cost_m + violation
        return math.sqrt(np.vdot(err, err).real / self.m)

    def residuals(self, x: NDArray) -> NDArray:
        err, _ = self._evaluate(x)
        return np.concatenate([err.real, err.imag])


def synthesize(
    phi_rad: ArrayLike,
    target_m: ArrayLike,
    coupler_point_m: ArrayLike,
    bounds: FourBarBounds,
    *,
    seed: int = 0,
    maxiter: int = 300,
    popsize: int = 15,
    polish: bool = True,
    check_range_rad: tuple[float, float] = _DEFAULT_CHECK_RANGE_RAD,
    n_check: int = 49,
) -> SynthesisResult:
    """Synthesise the crossed four-bar whose coupler point best follows a path.

    The coupler rotation is imposed (it is the input ``phi``); the attachments are
    searched so that the coupler point ``c`` passes through ``target[i]`` at
    ``phi[i]``.  After Cabrera et al. (2002): a global evolutionary search
    (``scipy.optimize.differential_evolution``, deterministic: fixed ``seed``,
    ``workers=1``, ``updating="immediate"``) of the RMS path error, where a linkage
    that does not stay crossed (hence assembled), or has a link shorter than
    :data:`MIN_LENGTH_M`, at ``phi = 0``, at a data angle or at one of ``n_check``
    angles spanning ``check_range_rad`` costs 1 m plus its constraint violation; then a
    bounded least-squares polish (trust-region reflective), walked back towards the
    global optimum until feasible and kept only if it improves the cost.

    Parameters
    ----------
    phi_rad : (m,) float, rad
        Coupler rotations of the samples.
    target_m : (m, 2) float, m
        Target positions of the coupler point, K coordinates.
    coupler_point_m : (2,) float, m
        The coupler point (e.g. the tibia origin), coupler coordinates.
    bounds : FourBarBounds
        Search box of the attachments.
    seed : int, optional
        Seed of the global search; the same seed gives the same result.
    maxiter : int, optional
        Maximum generations of the global search.
    popsize : int, optional
        Population size multiplier (``popsize * 8`` individuals).
    polish : bool, optional
        Whether to polish the global optimum with bounded least squares.
    check_range_rad : (float, float), optional
        Range over which the linkage must assemble and stay crossed, rad (default
        0–120°).
    n_check : int, optional
        Number of evenly spaced check angles over ``check_range_rad``.

    Returns
    -------
    SynthesisResult

    Raises
    ------
    ModelError
        If no crossed linkage assembling over the whole range is found in the box.
    InputError
        If the inputs' shapes do not match, they are not finite, or the check range is
        invalid.
    TypeError
        If ``bounds`` is not a :class:`FourBarBounds`.
    """
    if not isinstance(bounds, FourBarBounds):
        raise TypeError(f"bounds must be a FourBarBounds, got {type(bounds).__name__}")
    phi, target, c = _synthesis_inputs(phi_rad, target_m, coupler_point_m)
    lo_phi, hi_phi = (float(v) for v in check_range_rad)
    if not (math.isfinite(lo_phi) and math.isfinite(hi_phi) and lo_phi <= hi_phi) or n_check < 1:
        raise InputError(
            f"check_range_rad must be finite (lo, hi) with lo <= hi and n_check >= 1, got "
            f"{check_range_rad} and n_check = {n_check}"
        )
    # phi = 0 is always checked: the FourBar built from the result must cross there.
    check_phi = np.concatenate([[0.0], np.linspace(lo_phi, hi_phi, int(n_check))])
    lower, upper = bounds.lower_m, bounds.upper_m
    # Every coordinate is within B of the origin, so |p| <= 4 sqrt(2) B and any feasible
    # path error is below |c| + max |target| + 6 B: infeasible linkages cost more.
    reach = float(np.max(np.abs(np.concatenate([lower, upper]))))
    infeasible_cost_m = 1.0 + float(np.hypot(*c) + np.max(np.hypot(*target.T))) + 6.0 * reach
    problem = _Problem(phi, target, c, check_phi, infeasible_cost_m)

    de = differential_evolution(
        problem.cost,
        list(zip(lower, upper)),
        maxiter=maxiter,
        popsize=popsize,
        rng=seed,
        polish=False,
        workers=1,
        updating="immediate",
        init="latinhypercube",
        tol=0.0,
        atol=_DE_ATOL_M,
    )
    _, violation = problem._evaluate(de.x)
    if violation > 0.0:
        raise ModelError(
            "no crossed four-bar that assembles over phi in "
            f"[{math.degrees(lo_phi):.4g}, {math.degrees(hi_phi):.4g}] deg (and at the data "
            f"angles) was found inside the bounds after {problem.n_evaluations} evaluations "
            f"(least violation {violation:.3g}); widen the bounds, or check "
            "that the ACL boxes cross the PCL boxes and the tibial boxes lie distal to the "
            "femoral ones"
        )
    x_best, cost_best = np.asarray(de.x, dtype=float), float(de.fun)
    success, messages = bool(de.success), [f"global search: {de.message}"]

    if polish:
        ls = least_squares(
            problem.residuals,
            x_best,
            bounds=(lower, upper),
            method="trf",
            x_scale=upper - lower,
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
        )
        # The least-squares residuals know nothing of the constraints: walk the step back
        # towards the (feasible) global optimum until it is feasible and improving.
        step = np.asarray(ls.x, dtype=float) - x_best
        accepted = False
        for _ in range(30):
            cost = problem.cost(x_best + step)
            if cost < cost_best:
                x_best, cost_best, accepted = x_best + step, cost, True
                break
            step *= 0.5
        discarded = "" if accepted else " (no feasible improvement; discarded)"
        messages.append(f"polish: {ls.message}{discarded}")
        success = success and ls.status > 0

    err, _ = problem._evaluate(x_best)
    dist = np.abs(err)
    return SynthesisResult(
        fourbar=FourBar.from_vector(x_best),
        rms_m=float(np.sqrt(np.mean(dist * dist))),
        max_error_m=float(np.max(dist)),
        n_evaluations=problem.n_evaluations,
        success=success,
        message="; ".join(messages),
    )
