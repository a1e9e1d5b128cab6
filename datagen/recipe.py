"""Dataset recipes: TOML files in ``datasets/``, checked against a small schema.

A recipe (all lengths in m, times in s, densities in kg/m^3)::

    [dataset]
    name = "quickstart"        # the dataset's name (LagrangeBench "case")
    seed = 0                   # recipe seed: trajectory seeds derive from it
    card = "quickstart.md"     # dataset card, next to the recipe

    [splits]                   # trajectories per split
    train = 16
    valid = 4
    test = 4

    [simulation]
    dim = 2
    spacing = 0.025            # particle spacing [m]
    dt = 0.002                 # solver step [s]
    write_every = 5            # solver steps per stored frame
    frames = 40                # stored frames per trajectory (frame 0 = initial state)
    warmup_steps = 0           # solver steps before frame 0 (default 0)

    [output]
    compression = "lzf"

    [families.dam_break]       # one table per scene family; keys: see datagen.families
    weight = 1.0
    phases = [2, 4]

Bad input raises :class:`RecipeError` listing every problem, each naming the field
and the fix. ``overrides`` (``--set simulation.frames=10``) are applied before the check.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchmix.io import COMPRESSIONS, SPLITS

REPO_DATASETS = Path(__file__).resolve().parents[1] / "datasets"
"""Where the built-in recipes live (``datasets/`` beside ``datagen/``)."""


class RecipeError(ValueError):
    """A recipe is invalid; the message lists each bad field and how to fix it."""


_REQUIRED = object()


@dataclass(frozen=True)
class Field:
    """One recipe key: python type(s), default (or required), extra check, doc."""

    types: type | tuple[type, ...]
    default: Any = _REQUIRED
    check: Callable[[Any], str | None] | None = None
    doc: str = ""


def _positive(v: Any) -> str | None:
    return None if v > 0 and math.isfinite(v) else "must be > 0"


def _nonneg(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _at_least(n: int) -> Callable[[Any], str | None]:
    return lambda v: None if v >= n else f"must be >= {n}"


def _one_of(choices: Sequence[Any]) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else f"must be one of {list(choices)}"


NUMBER = (int, float)

SCHEMA: dict[str, dict[str, Field]] = {
    "dataset": {
        "name": Field(str, doc="dataset name"),
        "seed": Field(int, 0, _nonneg, "recipe seed (trajectory seeds derive from it)"),
        "description": Field(str, "", doc="one line on what the dataset holds"),
        "card": Field(str, "", doc="dataset card (Markdown) relative to the recipe"),
    },
    "splits": {s: Field(int, 0, _nonneg, f"number of {s} trajectories") for s in SPLITS},
    "simulation": {
        "dim": Field(int, check=_one_of((2, 3)), doc="2 or 3"),
        "spacing": Field(NUMBER, check=_positive, doc="particle spacing [m]"),
        "dt": Field(NUMBER, check=_positive, doc="solver time step [s]"),
        "write_every": Field(int, 1, _at_least(1), "solver steps per stored frame"),
        "frames": Field(int, check=_at_least(3), doc="stored frames per trajectory"),
        "solver": Field(str, "dfsph", doc="pressure solver (torchmix.SOLVERS)"),
        "mixture": Field(str, "dfmm", doc="mixture model (torchmix.MIXTURES)"),
        "support_factor": Field(NUMBER, 2.0, _positive, "kernel support radius / spacing"),
        "max_attempts": Field(int, 5, _at_least(1), "draws per trajectory before giving up"),
        "warmup_steps": Field(int, 0, _nonneg, "solver steps run before frame 0 (not "
                              "stored; a flow's start-up)"),
    },
    "output": {
        "compression": Field(str, "lzf", _one_of(COMPRESSIONS), "HDF5 compression"),
        "compression_level": Field(int, 4, _one_of(range(10)), "gzip level (0-9)"),
        "wall_layers": Field(int, 1, _nonneg, "wall particle layers stored (0: none)"),
        "connectivity_radius": Field(NUMBER, 0.0, _nonneg,
                                     "suggested graph radius [m]; 0: 1.45 * spacing"),
        "previews": Field(int, 3, _nonneg, "train trajectories rendered to PNG"),
    },
}


HASH_OMIT_DEFAULTS: dict[tuple[str, str], Any] = {("simulation", "warmup_steps"): 0}
"""Recipe fields newer than the built-in recipes' fingerprints, with the default at
which :attr:`Recipe.fingerprint` leaves them out."""


def _type_name(types: type | tuple[type, ...]) -> str:
    if types == NUMBER:
        return "a number"
    if isinstance(types, tuple):
        return " or ".join(t.__name__ for t in types)
    return {"str": "a string", "int": "an integer", "float": "a number"}.get(
        types.__name__, types.__name__)


def _isinstance(v: Any, types: type | tuple[type, ...]) -> bool:
    if isinstance(v, bool):
        return bool in (types if isinstance(types, tuple) else (types,))
    return isinstance(v, types)


@dataclass(frozen=True)
class Recipe:
    """A checked recipe: plain dict sections with every default filled in."""

    dataset: dict
    splits: dict
    simulation: dict
    output: dict
    families: dict
    source: str = "<memory>"

    def to_dict(self) -> dict:
        return {"dataset": self.dataset, "splits": self.splits, "simulation": self.simulation,
                "output": self.output, "families": self.families}

    @property
    def name(self) -> str:
        return self.dataset["name"]

    @property
    def seed(self) -> int:
        return self.dataset["seed"]

    @property
    def fingerprint(self) -> str:
        """sha256 of the resolved recipe: equal fingerprints make equal datasets. The
        families' order is part of it (the draw of a trajectory's family depends on it).
        Fields added after the first recipes (:data:`HASH_OMIT_DEFAULTS`) are left out
        while they hold their default, so that older recipes keep their fingerprint."""
        d = copy.deepcopy(self.to_dict())
        for (sec, key), default in HASH_OMIT_DEFAULTS.items():
            if d.get(sec, {}).get(key, default) == default:
                d.get(sec, {}).pop(key, None)
        text = json.dumps({**d, "family_order": list(self.families)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def connectivity_radius(self) -> float:
        r = float(self.output["connectivity_radius"])
        return r if r > 0 else 1.45 * float(self.simulation["spacing"])

    @property
    def card_path(self) -> Path | None:
        card = self.dataset.get("card")
        if not card or self.source.startswith("<"):
            return None
        return Path(self.source).parent / card

    def total(self) -> int:
        return sum(self.splits.values())


def find_recipe(spec: str | Path) -> Path:
    """Path of a recipe given as a file or as the name of a built-in one (``quickstart``)."""
    p = Path(spec)
    if p.is_file():
        return p
    for cand in (REPO_DATASETS / f"{spec}.toml", REPO_DATASETS / str(spec)):
        if cand.is_file():
            return cand
    known = sorted(q.stem for q in REPO_DATASETS.glob("*.toml"))
    raise RecipeError(f"recipe {str(spec)!r} not found: give a .toml path or one of {known}")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"simulation.frames=10"`` -> (["simulation", "frames"], 10); TOML values."""
    if "=" not in text:
        raise RecipeError(f"--set {text!r}: use KEY=VALUE, e.g. --set splits.train=4")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is taken as a string
    parts = [k.strip() for k in key.strip().split(".") if k.strip()]
    if not parts:
        raise RecipeError(f"--set {text!r}: empty key")
    return parts, value


def apply_overrides(raw: dict, overrides: Sequence[str]) -> dict:
    out = copy.deepcopy(raw)
    for text in overrides:
        parts, value = parse_override(text)
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise RecipeError(f"--set {text!r}: {p!r} is not a table")
        node[parts[-1]] = value
    return out


def load_recipe(spec: str | Path, overrides: Sequence[str] = ()) -> Recipe:
    """Read, override and check a recipe file (see the module docstring)."""
    path = find_recipe(spec)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(f"{path}: not valid TOML: {e}") from e
    return check_recipe(apply_overrides(raw, overrides), source=str(path))


def check_recipe(raw: Mapping[str, Any], source: str = "<memory>") -> Recipe:
    """Check a recipe dict against :data:`SCHEMA` and the families' parameter schemas."""
    from .families import FAMILIES  # families import this module's helpers

    errors: list[str] = []
    sections: dict[str, dict] = {}
    for key in raw:
        if key not in SCHEMA and key != "families":
            errors.append(f"unknown table [{key}]; known tables: "
                          f"{', '.join(f'[{k}]' for k in (*SCHEMA, 'families'))}")
    for sec, fields in SCHEMA.items():
        given = raw.get(sec, {})
        if not isinstance(given, Mapping):
            errors.append(f"[{sec}] must be a table")
            given = {}
        out = {}
        for key in given:
            if key not in fields:
                errors.append(f"[{sec}] unknown key {key!r}; known keys: {', '.join(fields)}")
        for key, f in fields.items():
            if key not in given:
                if f.default is _REQUIRED:
                    errors.append(f"[{sec}] {key} is required ({f.doc})")
                else:
                    out[key] = f.default
                continue
            v = given[key]
            if not _isinstance(v, f.types):
                errors.append(f"[{sec}] {key} must be {_type_name(f.types)} ({f.doc}), "
                              f"got {v!r}")
                continue
            if f.check is not None and (msg := f.check(v)) is not None:
                errors.append(f"[{sec}] {key} {msg} ({f.doc}), got {v!r}")
                continue
            out[key] = float(v) if f.types == NUMBER else v
        sections[sec] = out
    if sections["splits"] and sum(sections["splits"].values()) == 0:
        errors.append("[splits] needs at least one trajectory, e.g. train = 8")
    elif sections["splits"] and sections["splits"].get("train") == 0:
        errors.append("[splits] train = 0: the dataset's statistics (vel_std, acc_std, ... "
                      "in metadata.json, what a model normalises with) are computed on "
                      "the train split, so it needs at least one trajectory, e.g. train = 8")
    dim = sections["simulation"].get("dim")
    fams = raw.get("families", {})
    families: dict[str, dict] = {}
    if not isinstance(fams, Mapping) or not fams:
        errors.append(f"[families] needs at least one family table, e.g. [families.dam_break]; "
                      f"known families: {', '.join(FAMILIES)}")
        fams = {}
    for name, params in fams.items():
        fam = FAMILIES.get(name)
        if fam is None:
            errors.append(f"[families.{name}] unknown family; known: {', '.join(FAMILIES)}")
            continue
        if not isinstance(params, Mapping):
            errors.append(f"[families.{name}] must be a table")
            continue
        if dim in (2, 3):
            resolved, errs = fam.check_params(params, dim)
            errors += [f"[families.{name}] {e}" for e in errs]
            families[name] = resolved
    if errors:
        raise RecipeError(f"{source}: {len(errors)} problem(s) in the recipe:\n  - "
                          + "\n  - ".join(errors))
    return Recipe(dataset=sections["dataset"], splits=sections["splits"],
                  simulation=sections["simulation"], output=sections["output"],
                  families=families, source=source)
