"""Offline tables of knee muscle coefficients over a discretised workspace (paper §2.2).

The workspace is a min/max/step per joint coordinate.  A muscle's knee coefficient
C_i = −∂L_i/∂φ depends only on the coordinates its path spans (a vastus: knee only; the
hamstrings, rectus femoris, gracilis, sartorius and TFL: hip and knee; the gastrocnemii:
knee and ankle), so each muscle is tabulated on the grid of just those coordinates — a
test shows the coefficient is unchanged when the other coordinates move.  Online, C is
interpolated (multilinear) and ε (eq. 9, both signs of τ) follows from the interpolated
coefficients in 18 multiply-adds; this keeps the tables to ~1 MB where a 5-D ε table
would need ~70 MB, with the same result as interpolating ε on a full grid of the same
step up to interpolation error.  Queries outside the grid are reported, never
extrapolated.

File: ``tables.npz`` with a JSON header (format, version, model hash, muscle names and
areas, workspace, groups) and per group its axes and values.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .distribution import epsilon
from .errors import InputError, TableError

__all__ = [
    "JOINT_COORDINATES",
    "Workspace",
    "CoefficientTables",
    "build_tables",
    "load_tables",
    "save_tables",
    "model_hash",
    "muscle_dependencies",
]

JOINT_COORDINATES = ("hip_flexion", "hip_adduction", "hip_rotation", "knee_flexion", "ankle_flexion")
_HIP = ("hip_flexion", "hip_adduction", "hip_rotation")
TABLE_FORMAT = "lowlimb-tables"
TABLE_VERSION = 1


@dataclass(frozen=True)
class Workspace:
    """Limits and step per joint coordinate, rad: ``limits[name] = (min, max, step)``."""

    limits: dict

    def __post_init__(self):
        for name in JOINT_COORDINATES:
            if name not in self.limits:
                raise InputError(f"workspace lacks coordinate {name!r} (needs {', '.join(JOINT_COORDINATES)})")
            lo, hi, st = (float(x) for x in self.limits[name])
            if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo and st > 0):
                raise InputError(f"workspace {name}: need min < max and step > 0 (got {lo}, {hi}, {st} rad)")

    def axis(self, name: str) -> np.ndarray:
        lo, hi, st = (float(x) for x in self.limits[name])
        n = int(math.floor((hi - lo) / st + 1e-9)) + 1
        return lo + st * np.arange(n)

    @classmethod
    def from_degrees(cls, **limits_deg) -> "Workspace":
        return cls({k: tuple(math.radians(x) for x in v) for k, v in limits_deg.items()})

    @classmethod
    def default(cls) -> "Workspace":
        """Squats and seated robot exercises: hip flexion −10–120°, adduction and rotation
        ±15°, knee 0–120° every 2.5°, ankle −30–40°."""
        return cls.from_degrees(
            hip_flexion=(-10.0, 120.0, 10.0),
            hip_adduction=(-15.0, 15.0, 7.5),
            hip_rotation=(-15.0, 15.0, 7.5),
            knee_flexion=(0.0, 120.0, 2.5),
            ankle_flexion=(-30.0, 40.0, 5.0),
        )

    def to_json(self) -> dict:
        return {k: [float(x) for x in v] for k, v in self.limits.items()}


def muscle_dependencies(muscle) -> tuple[str, ...]:
    """Joint coordinates a muscle's knee coefficient depends on (from the segments it spans)."""
    segs = set(muscle.segments)
    deps = []
    if "pelvis" in segs:
        deps += list(_HIP)
    deps.append("knee_flexion")
    if "foot" in segs:
        deps.append("ankle_flexion")
    return tuple(deps)


def model_hash(model, muscle_set) -> str:
    """SHA-256 identifying the model (its URDF) and the muscle geometry a table was built for."""
    h = hashlib.sha256()
    h.update(str(model.description["urdf_sha256"]).encode())
    h.update(json.dumps(muscle_set.to_json_dict(), sort_keys=True).encode())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class _Group:
    coords: tuple
    muscles: np.ndarray  # indices into the muscle set
    start: np.ndarray
    step: np.ndarray
    n: np.ndarray
    values: np.ndarray  # (N_flat, m)
    y_index: np.ndarray  # positions of coords in JOINT_COORDINATES
    offsets: np.ndarray = field(repr=False, default=None)  # (2^d, d)
    strides: np.ndarray = field(repr=False, default=None)

    @property
    def shape(self) -> tuple:
        return tuple(int(x) for x in self.n)


def _make_group(coords, muscles, axes, values) -> _Group:
    d = len(coords)
    start = np.array([a[0] for a in axes])
    step = np.array([a[1] - a[0] if len(a) > 1 else 1.0 for a in axes])
    n = np.array([len(a) for a in axes])
    strides = np.array([int(np.prod(n[j + 1 :])) for j in range(d)], dtype=int)
    offsets = np.array(list(itertools.product((0, 1), repeat=d)), dtype=int)
    return _Group(
        coords=tuple(coords),
        muscles=np.asarray(muscles, int),
        start=start,
        step=step,
        n=n,
        values=np.asarray(values, float).reshape(int(np.prod(n)), len(muscles)),
        y_index=np.array([JOINT_COORDINATES.index(c) for c in coords], int),
        offsets=offsets,
        strides=strides,
    )


@dataclass(frozen=True, eq=False)
class CoefficientTables:
    """Knee muscle coefficients on the workspace, with interpolation.

    Attributes
    ----------
    muscle_names : tuple[str, ...]
    areas_m2 : (n,) float
    workspace : Workspace
    model_hash : str
    groups : tuple
    build_seconds : float
    """

    muscle_names: tuple
    areas_m2: np.ndarray
    workspace: Workspace
    model_hash: str
    groups: tuple
    build_seconds: float = 0.0

    @property
    def n_muscles(self) -> int:
        return len(self.muscle_names)

    @property
    def n_values(self) -> int:
        return int(sum(g.values.size for g in self.groups))

    def check_model(self, model, muscle_set, *, source: str = "tables") -> None:
        """Raise TableError if the tables were built for another model or muscle set."""
        h = model_hash(model, muscle_set)
        if h != self.model_hash:
            raise TableError(
                f"{source} were built for another model (hash {self.model_hash[:12]}…, this model {h[:12]}…); "
                "rebuild them with `lowlimb tables SUBJECT`"
            )

    def knee_coefficients(self, y: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """Interpolated knee coefficients C (n,) at joint coordinates ``y`` (5,), and whether
        ``y`` is inside the workspace (when not, C is NaN: never extrapolated)."""
        c = np.empty(self.n_muscles) if out is None else out
        inside = True
        for g in self.groups:
            u = (y[g.y_index] - g.start) / g.step
            i = np.floor(u).astype(int)
            if np.any(u < -1e-9) or np.any(u > g.n - 1 + 1e-9):
                inside = False
                c[g.muscles] = np.nan
                continue
            i = np.minimum(np.maximum(i, 0), g.n - 2)
            w = u - i
            flat = (i + g.offsets) @ g.strides
            wc = np.prod(np.where(g.offsets == 1, w, 1.0 - w), axis=1)
            c[g.muscles] = wc @ g.values[flat]
        return c, inside

    def knee_coefficients_batch(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`knee_coefficients` for Y (n_frames, 5): C (n_frames, n) and
        inside (n_frames,) bool; rows outside the workspace are NaN."""
        Y = np.asarray(Y, float)
        nf = Y.shape[0]
        C = np.empty((nf, self.n_muscles))
        inside = np.ones(nf, dtype=bool)
        for g in self.groups:
            u = (Y[:, g.y_index] - g.start) / g.step
            ok = np.all((u >= -1e-9) & (u <= g.n - 1 + 1e-9), axis=1)
            inside &= ok
            i = np.minimum(np.maximum(np.floor(u).astype(int), 0), g.n - 2)
            w = u - i
            flat = (i[:, None, :] + g.offsets[None]) @ g.strides  # (nf, 2^d)
            wc = np.prod(np.where(g.offsets[None] == 1, w[:, None, :], 1.0 - w[:, None, :]), axis=2)
            vals = np.einsum("fc,fcm->fm", wc, g.values[flat])
            vals[~ok] = np.nan
            C[:, g.muscles] = vals
        return C, inside

    def epsilon(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """ε⁺, ε⁻ (n,) at ``y`` (eq. 9 on the interpolated coefficients) and inside."""
        c, inside = self.knee_coefficients(y)
        ep, en = epsilon(c, self.areas_m2)
        return ep, en, inside


def build_tables(model, muscle_set, workspace: Workspace | None = None, *, progress: bool = False) -> CoefficientTables:
    """Compute the knee coefficients of every muscle on its dependency grid.

    Exact coefficients from :func:`lowlimb.muscles.moment_arms` (Jacobians through S) at
    each grid point; the coordinates a group does not depend on are held at 0.
    """
    from .model import closure_q, create_data
    from .muscles import moment_arms

    ws = workspace or Workspace.default()
    data = create_data(model)
    kidx = model.knee_index
    deps = [muscle_dependencies(m) for m in muscle_set.muscles]
    keys = sorted(set(deps), key=lambda k: (len(k), k))
    total = sum(int(np.prod([len(ws.axis(c)) for c in k])) for k in keys)
    done = 0
    t0 = time.perf_counter()
    groups = []
    for key in keys:
        mus = np.array([i for i, d in enumerate(deps) if d == key])
        axes = [ws.axis(c) for c in key]
        shape = tuple(len(a) for a in axes)
        vals = np.empty(shape + (len(mus),))
        y = np.zeros(5)
        for idx in itertools.product(*[range(s) for s in shape]):
            for c, j in zip(key, idx):
                y[JOINT_COORDINATES.index(c)] = axes[key.index(c)][j]
            q = closure_q(model, data, y)
            C = moment_arms(model, muscle_set, data, q)
            vals[idx] = C[mus, kidx]
            done += 1
            if progress and (done % 200 == 0 or done == total):
                _progress(done, total, t0)
        groups.append(_make_group(key, mus, axes, vals))
    if progress:
        sys.stderr.write("\n")
    return CoefficientTables(
        muscle_names=muscle_set.names,
        areas_m2=muscle_set.areas_m2,
        workspace=ws,
        model_hash=model_hash(model, muscle_set),
        groups=tuple(groups),
        build_seconds=time.perf_counter() - t0,
    )


def _progress(done: int, total: int, t0: float) -> None:
    frac = done / total
    bar = "#" * int(40 * frac)
    el = time.perf_counter() - t0
    eta = el / frac - el if frac > 0 else 0.0
    sys.stderr.write(f"\rtables [{bar:<40}] {done}/{total} poses, {el:5.1f} s, eta {eta:5.1f} s")
    sys.stderr.flush()


def save_tables(tables: CoefficientTables, path: str | Path) -> Path:
    """Write ``tables`` to an ``.npz`` file (deterministic content)."""
    path = Path(path)
    header = {
        "format": TABLE_FORMAT,
        "version": TABLE_VERSION,
        "model_hash": tables.model_hash,
        "muscle_names": list(tables.muscle_names),
        "areas_m2": [float(a) for a in tables.areas_m2],
        "workspace_rad": tables.workspace.to_json(),
        "build_seconds": tables.build_seconds,
        "groups": [{"coords": list(g.coords), "muscles": [int(i) for i in g.muscles]} for g in tables.groups],
        "units": "coefficients in m (N·m per N of muscle force per rad-based coordinate)",
    }
    arrays = {"header": np.array(json.dumps(header, sort_keys=True))}
    for k, g in enumerate(tables.groups):
        for j, c in enumerate(g.coords):
            arrays[f"g{k}_axis{j}"] = g.start[j] + g.step[j] * np.arange(g.n[j])
        arrays[f"g{k}_values"] = g.values.reshape(g.shape + (len(g.muscles),))
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def load_tables(path: str | Path, *, model=None, muscle_set=None) -> CoefficientTables:
    """Load tables; with ``model`` and ``muscle_set`` also check they were built for them."""
    path = Path(path)
    if not path.exists():
        raise TableError(f"table file {path} does not exist; build it with `lowlimb tables SUBJECT`")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise TableError(f"{path}: not a lowlimb table file ({e})") from e
    if header.get("format") != TABLE_FORMAT or header.get("version") != TABLE_VERSION:
        raise TableError(f"{path}: format {header.get('format')!r} v{header.get('version')}, expected {TABLE_FORMAT} v{TABLE_VERSION}")
    groups = []
    for k, gd in enumerate(header["groups"]):
        axes = [arrays[f"g{k}_axis{j}"] for j in range(len(gd["coords"]))]
        groups.append(_make_group(gd["coords"], gd["muscles"], axes, arrays[f"g{k}_values"]))
    t = CoefficientTables(
        muscle_names=tuple(header["muscle_names"]),
        areas_m2=np.asarray(header["areas_m2"], float),
        workspace=Workspace({k: tuple(v) for k, v in header["workspace_rad"].items()}),
        model_hash=header["model_hash"],
        groups=tuple(groups),
        build_seconds=float(header.get("build_seconds", 0.0)),
    )
    if model is not None and muscle_set is not None:
        t.check_model(model, muscle_set, source=str(path))
    return t
