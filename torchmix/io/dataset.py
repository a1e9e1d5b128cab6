"""Reading a dataset for training: windows, whole trajectories, and a PyG-style collate.

Samples are particle-major, as LagrangeBench returns them after its transpose:
``position [N, frames, D]``. Volume fractions and densities are padded with zeros to
the dataset's largest phase count ``K = metadata["phases"]["max"]`` so that every
sample has the same K. Particle counts N differ between trajectories; use
:func:`collate_particles` to batch them (particles concatenated, with a ``batch``
index per particle).

    ds = WindowDataset("data/quickstart", "train", input_length=6)
    dl = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=4,
                                     collate_fn=collate_particles)

or, the same in one call, ``loader(ds, batch_size=8, shuffle=True, num_workers=4)``
(:func:`loader`; every dataset here also has ``collate_fn = collate_particles``).
PyTorch's default collate cannot batch these samples (their N differ): always pass
:func:`collate_particles`.

A frame that cannot be read (a damaged file: every chunk carries a Fletcher-32
checksum) raises :class:`~torchmix.io.DatasetFormatError` naming the file, the
trajectory and the frame; impossible ``metadata.json`` values (zero standard
deviations, a radius <= 0, a ``sequence_length`` other than the stored frames, ...)
raise it when the dataset is opened (:func:`torchmix.io.checks.metadata_problems`).

Trajectories with emitters (growing particle sets, see :mod:`torchmix.io.format`):
by default (``inactive="drop"``) a sample holds only the fluid rows active at its
first frame (rows are never removed, so they stay active over the whole sample), all
typed fluid (0); rows emitted later in the sample's frames are left out (a model fed
these windows never sees the inflow appear). ``inactive="keep"`` returns every row
plus ``active`` [N, F] bool (True where a row is active fluid at that frame) and
type -1 for the fluid rows inactive at the first frame.

HDF5 files are opened lazily in the process that reads (each DataLoader worker opens
its own handles; handles inherited through ``fork`` are never reused).
"""

from __future__ import annotations

import bisect
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from .format import (
    PARTICLE_TYPES,
    DatasetFormatError,
    decode_attrs,
    get_group,
    load_metadata,
    open_split,
)

FLUID = PARTICLE_TYPES["fluid"]

PARTICLE_FIELDS = (
    "position", "target_position", "velocity", "target_velocity",
    "volume_fraction", "target_volume_fraction", "particle_type", "active", "target_active",
)
"""Keys of a sample whose first dimension is the particle index (concatenated by
:func:`collate_particles`); every other key is per trajectory and gets stacked."""


def collate_particles(samples: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Batch samples with different particle counts, PyG style.

    Per-particle tensors (:data:`PARTICLE_FIELDS`) are concatenated along the particle
    axis; per-trajectory tensors (``densities`` [1, K], ``Cm`` [1], ...) are concatenated
    into [B, ...]. Adds ``batch`` [sum N] (sample index of each particle) and ``ptr``
    [B + 1] (offsets: sample b owns particles ``ptr[b]:ptr[b+1]``).
    """
    if not samples:
        raise ValueError("collate_particles needs at least one sample")
    out: dict[str, torch.Tensor] = {}
    for key in samples[0]:
        out[key] = torch.cat([s[key] for s in samples], 0)
    counts = torch.tensor([s["position"].shape[0] for s in samples], dtype=torch.int64)
    out["batch"] = torch.repeat_interleave(torch.arange(len(samples)), counts)
    out["ptr"] = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
    return out


class _TrajectoryStore:
    """Lazy, per-process, LRU-cached access to the trajectory groups of one split."""

    def __init__(self, root: str | os.PathLike, split: str, max_open: int = 64) -> None:
        self.root = Path(root)
        self.split = split
        self.max_open = int(max_open)
        self.meta = load_metadata(self.root)
        count = self.meta["splits"].get(split, 0)
        index = self.meta.get("trajectories", {}).get(split)
        if index is None:  # scan the file (slower; metadata normally carries the index)
            index = []
            with open_split(self.root, split) as f:
                for key in sorted(f.keys()):
                    a = get_group(f, key).attrs
                    index.append({"key": key, "fluid_count": int(a["fluid_count"]),
                                  "wall_count": int(a["wall_count"]),
                                  "phase_count": int(a["phase_count"])})
        if len(index) != count:
            raise DatasetFormatError(
                f"{self.root}/metadata.json: split {split!r} lists {len(index)} trajectories "
                f"but splits.{split} = {count}; run `python -m torchmix.io validate "
                f"{self.root}`"
            )
        if count == 0:
            raise DatasetFormatError(f"{self.root}: split {split!r} holds no trajectories")
        from .checks import metadata_problems

        problems = metadata_problems(self.meta, self.root / "metadata.json")
        if problems:
            raise DatasetFormatError("; ".join(problems)
                                     + f"; run `python -m torchmix.io validate {self.root}`")
        self.index = index
        self.T = int(self.meta["sequence_length"])
        self.K = int(self.meta["phases"]["max"])
        self.D = int(self.meta["dim"])
        self._pid: int | None = None
        self._file: h5py.File | None = None
        self._groups: OrderedDict[str, tuple[h5py.Group, dict]] = OrderedDict()

    def __getstate__(self) -> dict:  # DataLoader workers get a copy without handles
        state = dict(self.__dict__)
        state.update(_pid=None, _file=None, _groups=OrderedDict())
        return state

    def group(self, i: int) -> tuple[h5py.Group, dict]:
        """Group of trajectory ``i`` and its decoded attributes, opened in this process."""
        if self._pid != os.getpid():
            self._file = open_split(self.root, self.split)
            self._groups = OrderedDict()
            self._pid = os.getpid()
        key = self.index[i]["key"]
        hit = self._groups.get(key)
        if hit is not None:
            self._groups.move_to_end(key)
            return hit
        g = get_group(self._file, key)
        stored = g["position"].shape[0] if "position" in g else None
        if stored != self.T:
            raise DatasetFormatError(
                f"{g.file.filename}: trajectory {self.split}/{key} stores {stored} frames but "
                f"{self.root}/metadata.json sequence_length is {self.T}; run `python -m "
                f"torchmix.io validate {self.root}`")
        hit = (g, decode_attrs(g.attrs))
        self._groups[key] = hit
        while len(self._groups) > self.max_open:  # an open group keeps its file open
            self._groups.popitem(last=False)
        return hit


INACTIVE = ("drop", "keep")
"""What the readers do with rows of growing particle sets that are not active fluid."""


def _frames(store: _TrajectoryStore, i: int, g: h5py.Group, name: str, start: int,
            stop: int, cols: slice | None = None) -> np.ndarray:
    """``g[name][start:stop, cols]``; a chunk that fails to read (checksum, truncation)
    is a :class:`DatasetFormatError` naming the file, trajectory and first bad frame."""
    ds = g[name]
    sel = (slice(start, stop),) if cols is None else (slice(start, stop), cols)
    try:
        return ds[sel]
    except (OSError, RuntimeError) as e:
        bad = start
        for t in range(start, stop):  # which frame
            try:
                ds[t]
            except (OSError, RuntimeError):
                bad = t
                break
        raise DatasetFormatError(
            f"{g.file.filename}: trajectory {store.split}/{store.index[i]['key']}, {name} "
            f"frame {bad} cannot be read ({e}): the file is damaged; delete it and re-run "
            f"generation (`python -m torchmix.io validate {store.root}` lists every damaged "
            "frame)") from e


def _sample(store: _TrajectoryStore, i: int, start: int, stop: int, split_at: int,
            fields: Sequence[str], walls: bool, inactive: str = "drop"
            ) -> dict[str, torch.Tensor]:
    g, attrs = store.group(i)
    nf, K = int(attrs["fluid_count"]), int(attrs["phase_count"])
    n = nf + int(attrs["wall_count"]) if walls else nf
    ne = int(attrs.get("emitted_count", 0))
    ptype = g["particle_type"][:n].astype(np.int64)
    rows = None  # rows of the sample (None: the first n)
    active = None
    if ne:
        ac = _frames(store, i, g, "active_count", start, stop)  # [F]
        a0 = int(ac[0])
        fluid = np.arange(n) < nf
        if inactive == "drop":
            rows = np.flatnonzero(~fluid | (np.arange(n) < a0))
            ptype = ptype[rows]
            ptype[: a0] = FLUID
        else:
            active = np.arange(n)[:, None] < ac[None, :]  # [n, F]
            ptype[: a0] = FLUID
    elif inactive == "keep":
        active = np.repeat((np.arange(n) < nf)[:, None], stop - start, 1)
    out: dict[str, torch.Tensor] = {}
    for name in fields:
        arr = _frames(store, i, g, name, start, stop, slice(0, n))  # [F, n, C], frames needed
        if rows is not None:
            arr = arr[:, rows]
        if name == "volume_fraction" and K < store.K:
            arr = np.concatenate([arr, np.zeros(arr.shape[:2] + (store.K - K,), arr.dtype)], -1)
        arr = torch.from_numpy(np.ascontiguousarray(arr.transpose(1, 0, 2)))  # [n, F, C]
        if split_at < arr.shape[1]:
            out[name] = arr[:, :split_at]
            out["target_" + name] = arr[:, split_at:]
        else:
            out[name] = arr
    if active is not None:
        act = torch.from_numpy(np.ascontiguousarray(active))
        if split_at < act.shape[1]:
            out["active"], out["target_active"] = act[:, :split_at], act[:, split_at:]
        else:
            out["active"] = act
    out["particle_type"] = torch.from_numpy(ptype)
    dens = np.zeros(store.K, np.float32)
    dens[:K] = attrs["densities"]
    out["densities"] = torch.from_numpy(dens)[None]
    for name in ("Cm", "Dm", "viscosity"):
        out[name] = torch.tensor([float(attrs[name])], dtype=torch.float32)
    out["trajectory"] = torch.tensor([i], dtype=torch.int64)
    out["frame"] = torch.tensor([start], dtype=torch.int64)
    return out


class WindowDataset(Dataset):
    """Training windows: ``input_length`` frames of history and ``target_length`` targets.

    Sample ``j`` is a dict of tensors (N particles of its trajectory, H = input_length,
    P = target_length, K = the dataset's largest phase count):

    * ``position`` [N, H, D] m, ``target_position`` [N, P, D] m
    * ``volume_fraction`` [N, H, K], ``target_volume_fraction`` [N, P, K]
    * ``velocity`` [N, H, D] m/s and ``target_velocity`` if ``"velocity"`` in ``fields``
    * ``particle_type`` [N] int64 (0 fluid, 1 wall)
    * ``densities`` [1, K] kg/m^3 (zero-padded), ``Cm`` [1] s, ``Dm`` [1] m^2/s,
      ``viscosity`` [1], ``trajectory`` [1] and ``frame`` [1] (first frame of the window)

    Args:
        root: dataset folder.
        split: ``"train"``, ``"valid"`` or ``"test"``.
        input_length: H, frames of history (LagrangeBench default 6).
        target_length: P, future frames to predict.
        stride: frames between the starts of consecutive windows.
        fields: per-frame datasets to read (``position`` is always read).
        walls: include the wall particles (LagrangeBench does) or only fluid.
        inactive: ``"drop"`` (default) or ``"keep"`` the rows of growing particle sets
            that are not active at the window's first frame (see the module docstring;
            ``"keep"`` adds ``active`` [N, H] and ``target_active`` [N, P]).
    """

    collate_fn = staticmethod(collate_particles)
    """The collate to batch these samples with (:func:`collate_particles`)."""

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        input_length: int = 6,
        target_length: int = 1,
        stride: int = 1,
        fields: Sequence[str] = ("position", "volume_fraction"),
        walls: bool = True,
        max_open_files: int = 64,
        inactive: str = "drop",
    ) -> None:
        self.inactive = _check_inactive(inactive)
        self.store = _TrajectoryStore(root, split, max_open_files)
        self.metadata = self.store.meta
        T = self.store.T
        if input_length < 1 or target_length < 0 or stride < 1:
            raise ValueError("need input_length >= 1, target_length >= 0 and stride >= 1")
        if input_length + target_length > T:
            raise ValueError(
                f"input_length + target_length = {input_length + target_length} exceeds the "
                f"sequence length {T} of {root}; use shorter windows"
            )
        self.input_length = int(input_length)
        self.target_length = int(target_length)
        self.stride = int(stride)
        self.fields = tuple(dict.fromkeys(("position", *fields)))
        self.walls = bool(walls)
        self.windows_per_trajectory = (T - input_length - target_length) // stride + 1
        self._cum = np.cumsum([self.windows_per_trajectory] * len(self.store.index)).tolist()

    def __len__(self) -> int:
        return self._cum[-1]

    def __getitem__(self, j: int) -> dict[str, torch.Tensor]:
        if not 0 <= j < len(self):
            raise IndexError(j)
        i = bisect.bisect_right(self._cum, j)
        w = j - (self._cum[i - 1] if i else 0)
        start = w * self.stride
        stop = start + self.input_length + self.target_length
        return _sample(self.store, i, start, stop, self.input_length, self.fields, self.walls,
                       self.inactive)


class TrajectoryDataset(Dataset):
    """Whole trajectories for rollouts: item ``i`` is trajectory ``i`` of the split.

    Same keys as :class:`WindowDataset` with all T frames in ``position`` [N, T, D]
    (and ``volume_fraction`` [N, T, K], ...) and no ``target_*`` keys, plus the
    trajectory's attributes under ``attrs`` when read with :meth:`attrs`. With emitters,
    ``inactive="drop"`` keeps the rows active at frame 0 (the poured stream is left
    out); ``"keep"`` returns every row with ``active`` [N, T].
    """

    collate_fn = staticmethod(collate_particles)
    """The collate to batch these samples with (:func:`collate_particles`)."""

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "valid",
        fields: Sequence[str] = ("position", "volume_fraction"),
        walls: bool = True,
        max_open_files: int = 16,
        inactive: str = "drop",
    ) -> None:
        self.inactive = _check_inactive(inactive)
        self.store = _TrajectoryStore(root, split, max_open_files)
        self.metadata = self.store.meta
        self.fields = tuple(dict.fromkeys(("position", *fields)))
        self.walls = bool(walls)

    def __len__(self) -> int:
        return len(self.store.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(i)
        T = self.store.T
        return _sample(self.store, i, 0, T, T, self.fields, self.walls, self.inactive)

    def attrs(self, i: int) -> dict[str, Any]:
        """Scene parameters of trajectory ``i`` (family, seed, densities, Cm, Dm, ...)."""
        return dict(self.store.group(i)[1])


def _check_inactive(inactive: str) -> str:
    if inactive not in INACTIVE:
        raise ValueError(f"inactive={inactive!r}; choose one of {', '.join(INACTIVE)}")
    return inactive


def loader(dataset: Dataset, batch_size: int = 8, shuffle: bool = False, **kwargs: Any
           ) -> DataLoader:
    """``torch.utils.data.DataLoader(dataset, ..., collate_fn=collate_particles)``: the
    loader for :class:`WindowDataset` / :class:`TrajectoryDataset` (PyTorch's default
    collate cannot stack their samples, whose particle counts differ). ``kwargs`` go
    to the DataLoader (``num_workers``, ``drop_last``, ...). Each batch is a dict as
    :func:`collate_particles` returns (particles concatenated, ``batch`` and ``ptr``)."""
    if "collate_fn" in kwargs:
        raise TypeError("loader() sets collate_fn=collate_particles; use "
                        "torch.utils.data.DataLoader directly for another collate")
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle,
                      collate_fn=collate_particles, **kwargs)
