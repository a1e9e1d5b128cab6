"""Check a dataset folder against the format schema and report every problem.

    python -m torchmix.io validate DIR [--full]
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .format import (
    EMITTER_FEATURES,
    FEATURES,
    METADATA_KEYS,
    OPTIONAL_FEATURES,
    PARTICLE_TYPES,
    SPLITS,
    TRAJECTORY_ATTRS,
    DatasetFormatError,
    get_group,
    load_metadata,
    open_split,
    trajectory_key,
)

ALPHA_SUM_TOL = 1e-3
"""How far stored fluid fraction rows (float32) may be from summing to one."""


@dataclass
class ValidationReport:
    """Result of :func:`validate`: ``problems`` (each names the file and the fix)."""

    path: str
    problems: list[str] = field(default_factory=list)
    trajectories: int = 0
    checked_frames: str = "every frame's checksums, the first and last frame's values"

    @property
    def ok(self) -> bool:
        return not self.problems

    def raise_if_problems(self) -> ValidationReport:
        """Raise :class:`DatasetFormatError` listing every problem (if any)."""
        if self.problems:
            raise DatasetFormatError(str(self))
        return self

    def __str__(self) -> str:
        if self.ok:
            return (f"{self.path}: OK ({self.trajectories} trajectories; checked "
                    f"{self.checked_frames})")
        lines = [f"{self.path}: {len(self.problems)} problem(s)"]
        lines += [f"  - {p}" for p in self.problems]
        return "\n".join(lines)


def validate(path: str | os.PathLike, full: bool = False) -> ValidationReport:
    """Check the dataset folder ``path``; return a report listing every problem found.

    Checks ``metadata.json`` (keys, types, format version, split counts, particle
    maximum), every split file and every trajectory group in it: datasets present with
    the schema's dtype and shape (T = sequence_length, D = dim, N = fluid + wall,
    K = phase_count), the required attributes, particle types, finite values, fluid
    fractions in [0, 1] summing to 1, positions inside ``bounds``; with emitters
    (``emitted_count``), ``active_count`` (int64 [T], non-decreasing, from
    ``fluid_count - emitted_count`` up to ``fluid_count``), the emitted rows' type -1 and
    that inactive rows are parked (at ``park_position``, velocity and fractions 0) and
    never fluid; the metadata's values (:func:`metadata_problems`). Every frame is read,
    which verifies its chunks' Fletcher-32 checksums (a damaged frame is reported with
    its file, trajectory and frame); the values of a frame (finite, fractions, bounds,
    parking) are checked in the first and last frame only, in every frame with
    ``full=True``.
    """
    root = Path(path)
    rep = ValidationReport(str(root))
    if full:
        rep.checked_frames = "every frame's checksums and values"
    P = rep.problems
    if not root.is_dir():
        P.append(f"{root} is not a folder")
        return rep
    try:
        meta = load_metadata(root)
    except DatasetFormatError as e:
        P.append(str(e))
        return rep
    mpath = root / "metadata.json"
    for key, typ in METADATA_KEYS.items():
        if key not in meta:
            P.append(f"{mpath}: missing key {key!r}")
        elif not isinstance(meta[key], typ) or isinstance(meta[key], bool):
            P.append(f"{mpath}: {key!r} has type {type(meta[key]).__name__}, "
                     f"expected {_tname(typ)}")
    if P:
        return rep
    D = meta["dim"]
    if D not in (2, 3):
        P.append(f"{mpath}: dim must be 2 or 3, got {D}")
        return rep
    bounds = np.asarray(meta["bounds"], np.float64)
    if bounds.shape != (D, 2) or np.any(bounds[:, 0] >= bounds[:, 1]):
        P.append(f"{mpath}: bounds must be [[lo, hi]] * dim with lo < hi, got {meta['bounds']}")
        bounds = None
    P += metadata_problems(meta, mpath)
    K_max = meta["phases"].get("max")
    if not isinstance(K_max, int) or not 1 <= K_max <= 8:
        P.append(f"{mpath}: phases.max must be an integer in 1..8, got {K_max!r}")
        K_max = 8
    T = meta["sequence_length"]
    n_max_seen = 0
    for split, count in meta["splits"].items():
        if not isinstance(count, int) or count < 0:
            P.append(f"{mpath}: splits.{split} must be a trajectory count, got {count!r}")
            continue
        lb = meta.get(f"num_trajs_{split}")
        if lb is not None and lb != count:
            P.append(f"{mpath}: num_trajs_{split}={lb} disagrees with splits.{split}={count}")
        if count == 0:
            continue
        try:
            f = open_split(root, split)
        except DatasetFormatError as e:
            P.append(str(e))
            continue
        with f:
            fpath = f.filename
            if f.attrs.get("format_version") is None:
                P.append(f"{fpath}: root attribute format_version is missing")
            keys = sorted(f.keys())
            expect = [trajectory_key(i) for i in range(count)]
            if keys != expect:
                missing = sorted(set(expect) - set(keys))
                extra = sorted(set(keys) - set(expect))
                P.append(f"{fpath}: expected groups 00000..{expect[-1]}; missing {missing[:10]}"
                         f"{'...' if len(missing) > 10 else ''}, unexpected {extra[:10]}")
            for key in keys:
                rep.trajectories += 1
                n_max_seen = max(n_max_seen, _check_group(
                    f, key, D, T, K_max, bounds, full, P,
                    {k: meta[k] for k in ("dt", "write_every")}))
    if n_max_seen > meta["num_particles_max"]:
        P.append(f"{mpath}: num_particles_max={meta['num_particles_max']} is below the "
                 f"largest trajectory ({n_max_seen} particles)")
    return rep


def metadata_problems(meta: dict, mpath: str | os.PathLike) -> list[str]:
    """Impossible values in ``metadata.json`` (already checked for keys and types): each
    problem names the key. Statistics: ``vel_*``/``acc_*`` (and ``stats.*``) D finite
    numbers, standard deviations > 0 (a model divides by them; 0 means an empty or
    motionless train split); ``dt`` > 0, ``write_every`` >= 1, ``frame_dt`` = ``dt *
    write_every``; ``default_connectivity_radius`` > 0; ``sequence_length`` >= 1 and
    LagrangeBench's ``sequence_length_<split>`` equal to it (that it matches the stored
    frames is checked per trajectory)."""
    P: list[str] = []
    D = meta.get("dim")
    for key in ("vel_mean", "vel_std", "acc_mean", "acc_std"):
        vals = meta.get(key)
        if not isinstance(vals, list) or len(vals) != D or not all(_finite(v) for v in vals):
            P.append(f"{mpath}: {key} must be {D} finite numbers, got {vals}")
        elif key.endswith("_std") and not all(v > 0 for v in vals):
            P.append(f"{mpath}: {key} must be > 0 in every component, got {vals} (the "
                     "train split's statistics; 0 means an empty or motionless train "
                     "split: regenerate with splits.train >= 1)")
    for name, st in (meta.get("stats") or {}).items():
        if not isinstance(st, dict) or "std" not in st:
            continue
        std = st["std"]
        if not isinstance(std, list) or not all(_finite(v) and v > 0 for v in std):
            P.append(f"{mpath}: stats.{name}.std must be {D} finite numbers > 0, got {std}")
    dt, we, fdt = meta.get("dt"), meta.get("write_every"), meta.get("frame_dt")
    if not _finite(dt) or dt <= 0:
        P.append(f"{mpath}: dt must be a solver step > 0 [s], got {dt!r}")
    if not isinstance(we, int) or isinstance(we, bool) or we < 1:
        P.append(f"{mpath}: write_every must be an integer >= 1, got {we!r}")
    elif _finite(dt) and dt > 0 and (not _finite(fdt)
                                     or abs(fdt - dt * we) > 1e-9 * max(abs(fdt), dt * we)):
        P.append(f"{mpath}: frame_dt={fdt!r} must equal dt * write_every = {dt} * {we} "
                 f"= {dt * we:.6g} s")
    r = meta.get("default_connectivity_radius")
    if not _finite(r) or r <= 0:
        P.append(f"{mpath}: default_connectivity_radius must be > 0 [m], got {r!r}")
    T = meta.get("sequence_length")
    if not isinstance(T, int) or isinstance(T, bool) or T < 1:
        P.append(f"{mpath}: sequence_length must be an integer >= 1, got {T!r}")
    else:
        for split in SPLITS:
            v = meta.get(f"sequence_length_{split}")
            if v is not None and v != T:
                P.append(f"{mpath}: sequence_length_{split}={v!r} disagrees with "
                         f"sequence_length={T}")
    return P


def _tname(typ) -> str:
    if isinstance(typ, tuple):
        return " or ".join(t.__name__ for t in typ)
    return typ.__name__


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and np.isfinite(v)


def _check_group(f: h5py.File, key: str, D: int, T: int, K_max: int, bounds, full: bool,
                 P: list[str], meta_steps: dict | None = None) -> int:
    where = f"{f.filename}[{key}]"
    meta_steps = meta_steps or {}
    try:
        g = get_group(f, key)
    except DatasetFormatError as e:
        P.append(str(e))
        return 0
    a = g.attrs
    for name, typ in TRAJECTORY_ATTRS.items():
        if name not in a:
            P.append(f"{where}: missing attribute {name!r}")
        elif not isinstance(a[name], typ):
            P.append(f"{where}: attribute {name!r} has type {type(a[name]).__name__}, "
                     f"expected {_tname(typ)}")
    counts = ("fluid_count", "wall_count", "phase_count")
    if any(name not in a or not isinstance(a[name], TRAJECTORY_ATTRS[name]) for name in counts):
        return 0  # shapes cannot be checked without the counts
    for name in ("dt", "write_every"):
        if name in a and name in meta_steps and _finite(meta_steps[name]) and not np.isclose(
                float(a[name]), float(meta_steps[name]), rtol=1e-9, atol=0.0):
            P.append(f"{where}: attribute {name}={a[name]} disagrees with metadata.json "
                     f"{name}={meta_steps[name]}")
    nf, nw, K = int(a["fluid_count"]), int(a["wall_count"]), int(a["phase_count"])
    N = nf + nw
    if not 1 <= K <= K_max:
        P.append(f"{where}: phase_count={K} outside 1..phases.max={K_max}")
    if "densities" in a and len(np.atleast_1d(a["densities"])) != K:
        P.append(f"{where}: densities has {len(a['densities'])} entries, phase_count is {K}")
    for name in ("stats", "params"):
        try:
            json.loads(a.get(name, "{}"))
        except (json.JSONDecodeError, TypeError):
            P.append(f"{where}: attribute {name!r} is not valid JSON")
    sym = {"T": T, "N": N, "D": D, "K": K}
    dsets = {}
    for name, spec in FEATURES.items():
        if name not in g:
            P.append(f"{where}: dataset {name!r} is missing")
            continue
        ds = g[name]
        if not isinstance(ds, h5py.Dataset):
            P.append(f"{where}: {name!r} is not a dataset")
            continue
        shape = tuple(sym[s] for s in spec["shape"])
        if ds.shape != shape:
            hint = ""
            if spec["shape"][0] == "T" and ds.ndim and ds.shape[0] != T:
                hint = (f"; metadata.json sequence_length={T} but the trajectory stores "
                        f"{ds.shape[0]} frames")
            P.append(f"{where}: {name} has shape {ds.shape}, expected {list(shape)} "
                     f"({', '.join(f'{s}={sym[s]}' for s in spec['shape'])}){hint}")
            continue
        if ds.dtype != np.dtype(spec["dtype"]):
            P.append(f"{where}: {name} has dtype {ds.dtype}, expected {spec['dtype']}")
            continue
        dsets[name] = ds
    for name, spec in OPTIONAL_FEATURES.items():
        if name not in g:
            continue
        ds = g[name]
        if not isinstance(ds, h5py.Dataset) or ds.ndim != 2 or ds.shape[0] != T:
            P.append(f"{where}: {name} must be a [T={T}, width] dataset, got "
                     f"{getattr(ds, 'shape', None)}")
        elif ds.dtype != np.dtype(spec["dtype"]):
            P.append(f"{where}: {name} has dtype {ds.dtype}, expected {spec['dtype']}")
        else:
            arr = _read(ds, slice(None), where, P)
            if arr is not None and not np.isfinite(arr).all():
                P.append(f"{where}: {name} has NaN/inf values")
    nb = int(a.get("body_count", 0))
    ne, active, park = _check_emitted(g, a, where, nf, T, D, bounds, P)
    if "particle_type" in dsets:
        pt = _read(dsets["particle_type"], slice(None), where, P)
        if pt is not None:
            known = set(PARTICLE_TYPES.values())
            bad = sorted(set(np.unique(pt).tolist()) - known)
            if bad:
                P.append(f"{where}: particle_type has unknown codes {bad} (known {sorted(known)})")
            emitted = PARTICLE_TYPES["emitted"]
            if ne:
                if np.any(pt[:nf - ne] != PARTICLE_TYPES["fluid"]) or np.any(
                        pt[nf - ne:nf] != emitted) or np.any(np.isin(pt[nf:], (0, emitted))):
                    P.append(f"{where}: particle_type must be 0 for the first fluid_count - "
                             f"emitted_count={nf - ne} particles, {emitted} for the next "
                             f"emitted_count={ne} (emitted rows) and a wall code for the rest")
            elif np.any(pt[:nf] != PARTICLE_TYPES["fluid"]) or np.any(pt[nf:] == 0):
                P.append(f"{where}: particle_type must be 0 for the first fluid_count={nf} "
                         "particles and non-zero for walls")
            if not ne and np.any(pt == emitted):
                P.append(f"{where}: particle_type {emitted} (emitted rows) needs the "
                         "emitted_count attribute and the active_count dataset")
            moving = PARTICLE_TYPES["moving_wall"]
            if nb and (np.any(pt[N - nb:] != moving) or np.any(pt[:N - nb] == moving)):
                P.append(f"{where}: the last body_count={nb} particles must be moving walls "
                         f"(type {moving}) and only those")
    values_at = set(range(T)) if full else {0, T - 1}
    for t in range(T):  # every frame is read: its chunks' checksums are verified
        for name in ("position", "velocity", "volume_fraction"):
            if name not in dsets:
                continue
            arr = _read(dsets[name], t, where, P)
            if arr is None or t not in values_at:
                continue
            bad = int((~np.isfinite(arr)).sum())
            if bad:
                P.append(f"{where}: {name}[{t}] has {bad} NaN/inf values")
                continue
            n_act = nf if active is None else int(active[t])
            if n_act < nf:  # inactive rows: parked, at rest, no fractions
                rest = arr[n_act:nf]
                if name == "position" and park is not None:
                    off = int((np.abs(rest - park).max(1) > 1e-6).sum()) if len(rest) else 0
                    if off:
                        P.append(f"{where}: position[{t}] has {off} inactive rows (from "
                                 f"active_count={n_act}) away from park_position")
                elif name != "position" and len(rest) and np.abs(rest).max() > 0:
                    P.append(f"{where}: {name}[{t}] of inactive rows (from active_count="
                             f"{n_act}) must be 0")
            if name == "volume_fraction":
                fl = arr[:n_act]
                if fl.size and (fl.min() < -1e-6 or fl.max() > 1 + 1e-6):
                    P.append(f"{where}: volume_fraction[{t}] outside [0, 1]")
                dev = np.abs(fl.sum(1) - 1.0).max() if n_act else 0.0
                if dev > ALPHA_SUM_TOL:
                    P.append(f"{where}: volume_fraction[{t}] fluid rows sum off 1 by {dev:.3g}")
            if name == "position" and bounds is not None:
                tol = 1e-4 * float((bounds[:, 1] - bounds[:, 0]).max())
                out = ((arr < bounds[:, 0] - tol) | (arr > bounds[:, 1] + tol)).any(1).sum()
                if out:
                    P.append(f"{where}: position[{t}] has {int(out)} particles outside bounds")
    return N


def _check_emitted(g: h5py.Group, a, where: str, nf: int, T: int, D: int, bounds,
                   P: list[str]) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """Check ``emitted_count``, ``park_position`` and ``active_count``; return (E, the
    active counts [T] or None, the park position [D] float32 or None)."""
    ne = a.get("emitted_count", 0)
    has = "active_count" in g
    if not isinstance(ne, (int, np.integer)) or isinstance(ne, bool) or not 0 <= ne <= nf:
        P.append(f"{where}: emitted_count must be an integer in 0..fluid_count={nf}, "
                 f"got {ne!r}")
        return 0, None, None
    ne = int(ne)
    if not ne:
        if has:
            P.append(f"{where}: active_count is present but emitted_count is missing or 0; "
                     "write both (trajectories with emitters) or neither")
        return 0, None, None
    park = None
    pp = a.get("park_position")
    if pp is None or np.shape(pp) != (D,) or not np.isfinite(np.asarray(pp, float)).all():
        P.append(f"{where}: park_position must be {D} finite numbers [m] (emitted_count="
                 f"{ne}), got {pp!r}")
    else:
        park = np.asarray(pp, np.float64).astype(np.float32)
        tol = 1e-6 * (1.0 + np.abs(bounds).max()) if bounds is not None else 0.0
        if bounds is not None and ((park < bounds[:, 0] - tol)
                                   | (park > bounds[:, 1] + tol)).any():  # float32 park
            P.append(f"{where}: park_position {park.tolist()} is outside bounds")
    if not has:
        P.append(f"{where}: emitted_count={ne} needs the active_count [T] dataset")
        return ne, None, park
    ds = g["active_count"]
    spec = EMITTER_FEATURES["active_count"]
    if not isinstance(ds, h5py.Dataset) or ds.shape != (T,):
        P.append(f"{where}: active_count must be a [T={T}] dataset, got "
                 f"{getattr(ds, 'shape', None)}")
        return ne, None, park
    if ds.dtype != np.dtype(spec["dtype"]):
        P.append(f"{where}: active_count has dtype {ds.dtype}, expected {spec['dtype']}")
        return ne, None, park
    ac = _read(ds, slice(None), where, P)
    if ac is None:
        return ne, None, park
    if ac[0] != nf - ne:
        P.append(f"{where}: active_count[0]={int(ac[0])} must be fluid_count - emitted_count "
                 f"= {nf - ne} (emitted rows are the ones inactive at frame 0)")
    if np.any(np.diff(ac) < 0) or ac.min() < nf - ne or ac.max() > nf:
        P.append(f"{where}: active_count must be non-decreasing within [{nf - ne}, {nf}] "
                 f"(fluid_count - emitted_count .. fluid_count), got {ac.min()}..{ac.max()}")
        return ne, None, park
    return ne, ac, park


def _read(ds: h5py.Dataset, sel, where: str, P: list[str]):
    try:
        return ds[sel]
    except (OSError, RuntimeError, ValueError) as e:
        what = f"frame {sel}" if isinstance(sel, int) else "data"
        P.append(f"{where}: {ds.name.split('/')[-1]} {what} cannot be read ({e}): "
                 f"{ds.file.filename} is damaged or truncated; delete it and re-run "
                 "generation")
        return None
