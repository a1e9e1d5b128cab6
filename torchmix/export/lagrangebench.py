"""Export a torchmix dataset as a LagrangeBench (0.2.0) dataset.

    torchmix export lagrangebench DATASET --out DIR

LagrangeBench's default configuration (``neighbors.backend = "jaxmd_vmap"``, no
override) trains on the result. What is written (see ``docs/lagrangebench.md``):

* ``train.h5``, ``valid.h5``, ``test.h5``: self-contained files (the data is copied,
  no external links), one group per trajectory (``"00000"``, ...) with
  ``position [T, N, D]`` float32 (m) and ``particle_type [N]`` int64, as
  ``lagrangebench.data.H5Dataset`` reads them, plus the extra field
  ``volume_fraction [T, N, K]`` float32 (LagrangeBench ignores it).
* One particle count N per dataset: trajectories with fewer rows get **pad rows**
  (type -1, LagrangeBench's ``NodeType.PAD_VALUE``) appended, at fixed positions
  above the top of ``bounds`` along the last axis, at least 2 connectivity radii from
  every real particle and from each other (see :func:`pad_slots`; why there:
  :data:`PAD_NOTE`).
* Positions in a frame that starts at 0: each trajectory is shifted so that the
  lower corner of its real particles (the inner wall layer of a closed container)
  is at the origin; ``bounds = [[0, L_d]]`` with ``L_d`` the largest extent of the
  real particles over the dataset (the inner wall layer of the largest container),
  so the ``bound`` feature is the distance to the walls.
* Phases as particle types (:func:`phase_type`): dominant phase at the first frame,
  phase 0 -> 0 (``FLUID``), phase k >= 1 -> 2 + k (3, 4, ..., 8; LagrangeBench
  integrates every type except 1, 2 and -1); static walls 1, moving walls 2.
* ``force.py`` with ``force_fn(r)`` = gravity in units of standard gravity, where
  gravity is non-zero (one vector for the whole dataset).
* ``metadata.json`` with LagrangeBench's keys and statistics computed as its own
  generator (``data_gen/lagrangebench_data/gen_dataset.py``) computes them: see
  :func:`lagrangebench_stats`.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .. import io as tio
from ..io import format as tfmt

PAD_TYPE = -1
"""LagrangeBench's ``NodeType.PAD_VALUE``: kinematic (positions from the data during
rollouts), left out of the loss and of the statistics."""
WALL_TYPE = 1
MOVING_WALL_TYPE = 2
KINEMATIC_TYPES = (PAD_TYPE, WALL_TYPE, MOVING_WALL_TYPE)
"""Types LagrangeBench's ``get_kinematic_mask`` treats as kinematic; every other type
is integrated by the model and counts in its loss."""
NODE_TYPE_SIZE = 9
"""LagrangeBench's ``NodeType.SIZE``: its GNS embeds types 0..8."""
MAX_PHASES = 1 + (NODE_TYPE_SIZE - 3)
"""Phases that fit into LagrangeBench's dynamic types (0, 3, 4, ..., 8): 7."""
STANDARD_GRAVITY = 9.80665
"""m/s^2; ``force.py`` returns gravity in this unit."""
PAD_SPACING = 2.0
"""Pad rows are this many connectivity radii apart (and from every real particle)."""
TOP_MARGIN = 0.01
"""Upper bounds are the largest extent plus this fraction of the connectivity radius,
so that a wall particle on the upper bound still hashes into the last cell of
JAX-MD's cell list (``int(x / cell_size) < cells_per_side``)."""
SPLITS = tio.SPLITS

PAD_NOTE = (
    "LagrangeBench 0.2.0 with jax-sph 0.0.3 builds its neighbour list with JAX-MD's "
    "cell list over box = bounds[:, 1] - bounds[:, 0] (origin 0): a particle's cell is "
    "int(x / cell_size), hashed as ix + iy * nx (+ iz * nx * ny). A pad row above the "
    "top of the bounds along the last axis hashes past the last cell, is dropped from "
    "the cell list (out-of-range scatter) and gets no candidate neighbours; candidates "
    "are pruned by true distance anyway, and every pad is >= 2 radii from every real "
    "particle and every other pad, so pads link to nothing under any backend. Real "
    "particles are all inside the bounds (outside them JAX-MD's hashing would alias "
    "and lose real edges)."
)


class ExportError(RuntimeError):
    """The export cannot be done; the message says why and how to fix it."""


def phase_type(k: int) -> int:
    """LagrangeBench particle type of phase ``k`` (0 -> 0, k >= 1 -> 2 + k)."""
    if not 0 <= int(k) < MAX_PHASES:
        raise ExportError(f"phase {k}: LagrangeBench has dynamic types for {MAX_PHASES} "
                          "phases at most (types 0, 3..8)")
    return 0 if int(k) == 0 else 2 + int(k)


def type_names(K: int) -> dict[str, int]:
    """The documented type mapping of an export with ``K`` phases."""
    out = {"pad": PAD_TYPE, "wall": WALL_TYPE, "moving_wall": MOVING_WALL_TYPE}
    out.update({f"phase{k}": phase_type(k) for k in range(K)})
    return out


def pad_slots(count: int, box: np.ndarray, radius: float) -> np.ndarray:
    """``count`` pad positions [count, D] m: a grid ``PAD_SPACING * radius`` apart,
    inside ``[0, box)`` on every axis but the last, and from ``box[-1] + 2 radius``
    upwards on the last axis (above the top of the bounds; see :data:`PAD_NOTE`)."""
    box = np.asarray(box, np.float64)
    D = len(box)
    h = PAD_SPACING * radius
    per = [max(1, int((box[d] - h) // h) + 1) for d in range(D - 1)]
    layer = int(np.prod(per)) if per else 1
    idx = np.arange(int(count))
    out = np.zeros((int(count), D))
    rest = idx % layer
    for d in range(D - 1):
        out[:, d] = 0.5 * h + (rest % per[d]) * h
        rest = rest // per[d]
    out[:, D - 1] = box[D - 1] + h + (idx // layer) * h
    return out


# ---------------------------------------------------------------------------------
# reading one torchmix trajectory into LagrangeBench rows
# ---------------------------------------------------------------------------------
def _real_mask(tr: dict) -> np.ndarray:
    """[T, N] True where a row holds a real particle at that frame (not a parked
    emitter row)."""
    pt = tr["particle_type"]
    T = tr["position"].shape[0]
    nf = int(tr["attrs"]["fluid_count"])
    m = np.ones((T, len(pt)), bool)
    if "active_count" in tr:
        rows = np.arange(len(pt))
        m &= ~((rows[None] < nf) & (rows[None] >= tr["active_count"][:, None]))
    return m


def _types(tr: dict) -> np.ndarray:
    """LagrangeBench types [N] of the rows of a torchmix trajectory."""
    pt = tr["particle_type"]
    alpha0 = tr["volume_fraction"][0]
    out = np.full(len(pt), PAD_TYPE, np.int64)
    fluid = pt == tfmt.PARTICLE_TYPES["fluid"]
    dom = np.argmax(alpha0, axis=1)
    out[fluid] = [phase_type(k) for k in dom[fluid]]
    out[pt == tfmt.PARTICLE_TYPES["wall"]] = WALL_TYPE
    out[pt == tfmt.PARTICLE_TYPES["moving_wall"]] = MOVING_WALL_TYPE
    return out  # emitted rows (torchmix -1) stay -1: kinematic in LagrangeBench


def trajectory_moments(position: np.ndarray, particle_type: np.ndarray) -> tuple:
    """Per-trajectory ``(vel mean, acc mean, vel mean square, acc mean square)`` [D] of
    the dynamic rows (every type but -1, 1, 2) of ``position [T, N, D]``, velocity and
    acceleration as first and second differences per frame (see
    :func:`lagrangebench_stats`)."""
    dyn = ~np.isin(particle_type, KINEMATIC_TYPES)
    r = position[:, dyn].astype(np.float64)
    vel = r[1:] - r[:-1]
    acc = vel[1:] - vel[:-1]
    return (vel.mean((0, 1)), acc.mean((0, 1)), (vel**2).mean((0, 1)),
            (acc**2).mean((0, 1)))


def lagrangebench_stats(moments: list[tuple]) -> dict[str, list]:
    """``vel_mean/vel_std/acc_mean/acc_std`` as LagrangeBench's generator computes them
    (``compute_statistics_h5`` in ``data_gen/lagrangebench_data/gen_dataset.py``): over
    the trajectories of **all** splits, over the particles it treats as fluid (here
    every dynamic type, i.e. every phase; not pads, walls or emitter rows); the mean is
    the mean of per-trajectory means, the std the square root of the mean over
    trajectories of the mean squared deviation from that mean (each trajectory weighs
    the same); a std below 1e-7 becomes 1.

    Args:
        moments: :func:`trajectory_moments` of every trajectory.
    """
    vm, am, v2, a2 = (np.asarray(c) for c in zip(*moments, strict=True))
    vel_mean, acc_mean = vm.mean(0), am.mean(0)
    # mean over trajectories of E_i[(v - m)^2] = E_i[v^2] - 2 m E_i[v] + m^2
    vel_std = np.sqrt(np.maximum((v2 - 2 * vel_mean * vm + vel_mean**2).mean(0), 0.0))
    acc_std = np.sqrt(np.maximum((a2 - 2 * acc_mean * am + acc_mean**2).mean(0), 0.0))
    vel_std = np.where(vel_std < 1e-7, 1.0, vel_std)
    acc_std = np.where(acc_std < 1e-7, 1.0, acc_std)
    return {"vel_mean": vel_mean.tolist(), "vel_std": vel_std.tolist(),
            "acc_mean": acc_mean.tolist(), "acc_std": acc_std.tolist()}


def _force_py(g: np.ndarray, band: dict | None = None) -> str:
    vals = ", ".join(repr(float(v) / STANDARD_GRAVITY) for v in g)
    if band is not None:  # torchmix.BandForce: +a where r[axis] <= at, -a above
        bvals = ", ".join(repr(float(v) / STANDARD_GRAVITY) for v in band["acceleration"])
        return (
            '"""External force of this torchmix export, as LagrangeBench reads it\n'
            "(lagrangebench.data.H5Dataset imports force_fn from force.py): gravity\n"
            f"{[float(v) for v in g]} m/s^2 plus the band force {band['acceleration']} m/s^2 "
            f"where r[{band['axis']}] <= {band['at']!r} m and its negative above (reverse "
            f"Poiseuille flow), in units of standard gravity ({STANDARD_GRAVITY} m/s^2).\"\"\"\n\n"
            "import jax.numpy as jnp\n\n"
            f"GRAVITY = ({vals},)\n"
            f"BAND = ({bvals},)\n"
            f"BAND_AXIS = {int(band['axis'])}\n"
            f"BAND_AT = {float(band['at'])!r}\n\n\n"
            "def force_fn(r):\n"
            '    """Force feature of one particle at position r [dim] m."""\n'
            "    sign = jnp.where(r[BAND_AXIS] > BAND_AT, -1.0, 1.0)\n"
            "    return (jnp.asarray(GRAVITY, dtype=r.dtype)\n"
            "            + sign * jnp.asarray(BAND, dtype=r.dtype))\n"
        )
    return (
        '"""External force of this torchmix export, as LagrangeBench reads it\n'
        "(lagrangebench.data.H5Dataset imports force_fn from force.py): gravity\n"
        f"{[float(v) for v in g]} m/s^2 in units of standard gravity "
        f"({STANDARD_GRAVITY} m/s^2),\nthe same for every particle.\"\"\"\n\n"
        "import jax.numpy as jnp\n\n"
        f"GRAVITY = ({vals},)\n\n\n"
        "def force_fn(r):\n"
        '    """Force feature of one particle at position r [dim] m."""\n'
        "    return jnp.zeros_like(r) + jnp.asarray(GRAVITY, dtype=r.dtype)\n"
    )


def _prepare_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        out.mkdir(parents=True)
        return
    if not any(out.iterdir()):
        return
    marker = out / "metadata.json"
    if overwrite and marker.exists() and "torchmix_export" in json.loads(marker.read_text()):
        shutil.rmtree(out)
        out.mkdir(parents=True)
        return
    if overwrite:
        raise ExportError(f"{out} exists and is not a torchmix LagrangeBench export; "
                          "refusing to delete it")
    raise ExportError(f"{out} already exists; choose another --out or pass --overwrite to "
                      "replace an export there")


def export_lagrangebench(
    dataset: str | os.PathLike,
    out: str | os.PathLike,
    *,
    overwrite: bool = False,
    progress: Callable[[str, str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Write the torchmix dataset folder ``dataset`` as a LagrangeBench dataset in
    ``out`` (see the module docstring); returns the written ``metadata.json`` object.

    Args:
        dataset: a finished torchmix dataset folder (``metadata.json``).
        out: output folder (must be empty or absent, unless ``overwrite`` and it holds
            an earlier export).
        progress: called as ``progress(split, key, n_done, n_total)`` per trajectory.
    """
    src = Path(dataset)
    try:
        meta = tio.load_metadata(src)
    except tio.DatasetFormatError as e:
        raise ExportError(str(e)) from e
    dim = int(meta["dim"])
    radius = float(meta["default_connectivity_radius"])
    K = int(meta["phases"]["max"])
    if K > MAX_PHASES:
        raise ExportError(f"{src}: {K} phases, but LagrangeBench has dynamic particle "
                          f"types for {MAX_PHASES} at most (0, 3..8)")
    keys = {s: [e["key"] for e in meta.get("trajectories", {}).get(s, [])] for s in SPLITS}
    if not keys["train"]:
        raise ExportError(f"{src}: the train split is empty; LagrangeBench needs train, "
                          "valid and test trajectories")
    for s in ("valid", "test"):
        if not keys[s]:
            raise ExportError(f"{src}: split {s!r} is empty; LagrangeBench's main.py opens "
                              "train, valid and test (generate with splits.{s} >= 1)")

    # pass 1: frames, row counts, extents and gravity of every trajectory
    lows: dict[tuple[str, str], np.ndarray] = {}
    extent = np.zeros(dim)
    n_max, T, gravity, band, first = 0, None, None, None, True
    for s in SPLITS:
        for key in keys[s]:
            tr = tio.read_trajectory(src, s, key)
            x = tr["position"]
            real = _real_mask(tr)
            xr = x[real]
            lo, hi = xr.min(0).astype(np.float64), xr.max(0).astype(np.float64)
            lows[(s, key)] = lo
            extent = np.maximum(extent, hi - lo)
            n_max = max(n_max, x.shape[1])
            if T is None:
                T = x.shape[0]
            elif x.shape[0] != T:
                raise ExportError(f"{src}/{s}.h5[{key}]: {x.shape[0]} frames, others "
                                  f"{T}; LagrangeBench needs one length per dataset")
            bf = tr["attrs"].get("body_force")
            bf = json.loads(bf) if isinstance(bf, str) else bf
            if first:
                band, first = bf, False
            elif bf != band:
                raise ExportError(f"{src}/{s}.h5[{key}]: body force {bf} differs from "
                                  f"{band}; LagrangeBench reads one force.py per dataset")
            g = np.asarray(tr["attrs"]["gravity"], np.float64)
            if gravity is None:
                gravity = g
            elif not np.allclose(g, gravity):
                raise ExportError(f"{src}/{s}.h5[{key}]: gravity {g.tolist()} differs from "
                                  f"{gravity.tolist()}; LagrangeBench reads one force.py "
                                  "per dataset: export datasets with one gravity")
    bounds = np.stack([np.zeros(dim), extent + TOP_MARGIN * radius], 1)
    # periodic axes: the box is the period (LagrangeBench's displacements wrap over
    # bounds), every trajectory shifted by the domain's lower corner, not its particles'
    pbc = [bool(p) for p in meta.get("periodic_boundary_conditions", [False] * dim)]
    src_bounds = np.asarray(meta["bounds"], np.float64)
    for k in range(dim):
        if pbc[k]:
            bounds[k] = (0.0, src_bounds[k, 1] - src_bounds[k, 0])
            for key in lows:
                lows[key][k] = src_bounds[k, 0]
    box = bounds[:, 1] - bounds[:, 0]
    if band is not None:
        ax = int(band["axis"])
        if not pbc[ax]:
            raise ExportError(f"{src}: the band force's axis {ax} is not periodic; each "
                              "trajectory is shifted by its own lower corner along it, so one "
                              "force.py cannot place the band's plane: export periodic ones")
        band = dict(band, at=float(band["at"]) - float(src_bounds[ax, 0]))

    outp = Path(out)
    _prepare_out(outp, overwrite)
    # pass 2: write the splits and gather the statistics
    stats_in: list[tuple] = []
    index: dict[str, list[dict]] = {s: [] for s in SPLITS}
    total = sum(len(v) for v in keys.values())
    done = 0
    for s in SPLITS:
        tmp = tfmt._tmp_name(outp / f"{s}.h5")
        try:
            with h5py.File(tmp, "w") as f:
                f.attrs["source"] = str(src)
                f.attrs["split"] = s
                for i, key in enumerate(keys[s]):
                    tr = tio.read_trajectory(src, s, key)
                    tr["key"] = key
                    entry = _write_one(f, tfmt.trajectory_key(i), tr, lows[(s, key)], n_max,
                                       K, box, radius, stats_in)
                    index[s].append({"key": tfmt.trajectory_key(i), "source_key": key,
                                     **entry})
                    done += 1
                    if progress is not None:
                        progress(s, key, done, total)
            os.replace(tmp, outp / f"{s}.h5")
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    has_force = band is not None or (gravity is not None and bool(np.any(gravity != 0)))
    if has_force:
        tio.atomic_write_text(outp / "force.py", _force_py(gravity, band))
    lb = _metadata(meta, src, dim, bounds, n_max, T, K, keys, index,
                   lagrangebench_stats(stats_in), gravity, has_force, pbc)
    tio.atomic_write_text(outp / "metadata.json", json.dumps(lb, indent=1) + "\n")
    return lb


def _write_one(f: h5py.File, name: str, tr: dict, lo: np.ndarray, n_max: int, K: int,
               box: np.ndarray, radius: float, stats_in: list[tuple]) -> dict:
    """Write one trajectory group (shifted, typed, padded); returns its index entry."""
    x = tr["position"].astype(np.float64) - lo
    T, n, D = x.shape
    real = _real_mask(tr)
    types = np.concatenate([_types(tr), np.full(n_max - n, PAD_TYPE, np.int64)])
    parked = ~real  # emitter rows not yet emitted: each to a pad slot of its own
    parked_rows = np.flatnonzero(parked.any(0))
    slots = pad_slots(len(parked_rows) + n_max - n, box, radius)
    pos = np.empty((T, n_max, D), np.float32)
    pos[:, :n] = x
    for j, r in enumerate(parked_rows):
        pos[parked[:, r], r] = slots[j]
    pos[:, n:] = slots[len(parked_rows):]
    alpha = np.zeros((T, n_max, K), np.float32)
    a = tr["volume_fraction"]
    alpha[:, :n, : a.shape[2]] = a
    alpha[:, :n][parked] = 0.0
    g = f.create_group(name)
    kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True,
          "chunks": (1, n_max, D)}
    g.create_dataset("position", data=pos, **kw)
    g.create_dataset("particle_type", data=types)
    g.create_dataset("volume_fraction", data=alpha, **{**kw, "chunks": (1, n_max, K)})
    attrs = tr["attrs"]
    for k, v in attrs.items():
        if k == "stats":
            continue  # torchmix's per-trajectory moments are of the unshifted data
        g.attrs[k] = json.dumps(tfmt._jsonable(v)) if isinstance(v, (dict, list)) and \
            k not in ("densities", "gravity", "park_position") else v
    g.attrs["source_key"] = tr["key"]
    g.attrs["frame_shift"] = -lo
    g.attrs["real_rows"] = n
    g.attrs["pad_rows"] = n_max - n
    stats_in.append(trajectory_moments(pos, types))
    return {"family": attrs.get("family", ""), "real_rows": int(n), "pad_rows": int(n_max - n),
            "emitter_rows": int(len(parked_rows)), "frame_shift": (-lo).tolist()}


def _metadata(meta: dict, src: Path, dim: int, bounds: np.ndarray, n_max: int, T: int,
              K: int, keys: dict, index: dict, stats: dict, gravity, has_force: bool,
              pbc: list) -> dict:
    counts = {s: len(keys[s]) for s in SPLITS}
    lb: dict[str, Any] = {
        "case": str(meta.get("case", src.name)).upper(),
        "solver": meta.get("solver", "torchmix"),
        "dim": dim,
        "dx": float(meta["dx"]),
        "dt": float(meta["dt"]),
        "write_every": int(meta["write_every"]),
        "frame_dt": float(meta["frame_dt"]),
        "bounds": bounds.tolist(),
        "periodic_boundary_conditions": list(pbc),
        "default_connectivity_radius": float(meta["default_connectivity_radius"]),
        "num_particles_max": int(n_max),
    }
    for s in SPLITS:
        lb[f"num_trajs_{s}"] = counts[s]
        lb[f"sequence_length_{s}"] = int(T) - 1  # LagrangeBench: frames - 1
    lb.update(stats)
    lb["stats_note"] = ("vel/acc per frame ([m/frame], [m/frame^2]) over all splits, "
                        "dynamic types only (every phase), each trajectory weighted "
                        "equally: LagrangeBench's gen_dataset.py compute_statistics_h5")
    lb["particle_types"] = type_names(K)
    lb["phase_type_rule"] = ("dominant phase (argmax volume fraction) at frame 0; phase 0 "
                             "-> 0, phase k >= 1 -> 2 + k; -1 pads and not-yet-emitted "
                             "rows (kinematic in LagrangeBench)")
    lb["extra_fields"] = {"volume_fraction": {"shape": ["T", "N", "K"], "K": K,
                                              "dtype": "float32", "unit": "1",
                                              "note": "0 on walls and pads"}}
    lb["gravity"] = None if gravity is None else [float(v) for v in gravity]
    phys = meta.get("physics")
    if phys:  # the physical parameters (datagen.benchmarks), with LagrangeBench's names
        lb["physics"] = phys
        nu = phys.get("kinematic_viscosity")
        if isinstance(nu, list) and len(nu) == 1:
            lb["viscosity"] = float(nu[0])  # LagrangeBench's key (rho = 1: nu = mu)
        if isinstance(phys.get("reynolds"), (int, float)):
            lb["reynolds"] = float(phys["reynolds"])
        if isinstance(phys.get("body_force"), dict):
            acc = phys["body_force"]["acceleration"]
            lb["g_ext_magnitude"] = float(np.linalg.norm(acc))
        elif gravity is not None:
            lb["g_ext_magnitude"] = float(np.linalg.norm(gravity))
    lb["force_py"] = ("force_fn(r) = gravity / 9.80665 m/s^2" if has_force else None)
    lb["pad_placement"] = PAD_NOTE
    lb["frame"] = ("each trajectory shifted by its group attribute frame_shift [m] so "
                   "that the lower corner of its real particles is at 0; bounds = [0, "
                   "largest extent of the real particles + 0.01 radius]")
    if any(pbc):
        lb["frame"] += ("; along the periodic axes (periodic_boundary_conditions) the "
                        "shift is minus the domain's lower corner and bounds = [0, the "
                        "period]")
    lb["torchmix_export"] = {
        "format": "lagrangebench", "lagrangebench_version": "0.2.0",
        "source": str(src), "source_case": meta.get("case"),
        "source_format_version": meta.get("format_version"),
        "provenance": meta.get("provenance", {}),
        "trajectories": index,
    }
    return lb
