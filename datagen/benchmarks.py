"""Scene families of LagrangeBench's seven datasets (Toshev et al. 2023; the data made with
JAX-SPH v0.0.2, its ``cases/*.yaml`` and LagrangeBench's ``data_gen/lagrangebench_data``
scripts): ``taylor_green`` (tgv2d, tgv3d), ``reverse_poiseuille`` (rpf2d, rpf3d),
``cavity`` (ldc2d, ldc3d) and ``lb_dam_break`` (dam2d). Registered in
:data:`datagen.families.FAMILIES`; the recipes are ``datasets/{tgv,rpf,ldc,dam}{2,3}d.toml``.

Units are LagrangeBench's nondimensional ones read as SI (lengths in m, times in s,
rho = 1000 kg/m^3 instead of their 1: only kinematic quantities enter). Every family:

* defaults to LagrangeBench's single phase; ``phases`` > 1 splits the fluid into K
  regions (bands or pillars, see each family) of the phases' ``densities`` [kg/m^3] and
  ``kinematic_viscosity`` [m^2/s] (one range, each phase draws its own), mixed by the
  recipe's ``simulation.mixture`` (``dfmm`` with the drawn ``Cm``, ``Dm``);
* randomises what LagrangeBench's trajectories differ by, their seeds' initial
  particle disorder: each particle is displaced from the cell-centred lattice by
  ``jitter`` x spacing (uniform in [-1, 1] per axis; LagrangeBench relaxes a
  0.25-spacing noise with the transport-velocity solver instead, which torchmix does not
  have); ``taylor_green`` also shifts the vortex field by a random offset (the same flow,
  sampled at other particles);
* stores its physical parameters (Reynolds number, kinematic viscosity, body force, lid
  velocity, periodicity, the reference length and speed) as the trajectory's ``physics``
  attribute, collected into ``metadata.json`` -> ``physics``.

Pressure solver (the recipe's ``simulation.solver``): the filled, closed boxes
(``taylor_green``, ``reverse_poiseuille`` periodic, ``cavity`` walled) need a pressure
that pulls as well as pushes; only WCSPH has it (``Scene.negative_pressure``, set here
for the periodic boxes), DFSPH and IISPH raise a SceneError there. The cavity uses
WCSPH's pushing-only pressure (``negative_pressure`` made the fluid leave the lid, see
``torchmix.validate``'s cavity section). ``lb_dam_break`` has a free surface and runs
with any solver.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

import torchmix as tm

from .family import Family, Param, Sample, _int, _logu, _u

LB = "LagrangeBench (Toshev et al. 2023), JAX-SPH v0.0.2 cases"


def _phase_params(nu: float, dens: float = 1000.0) -> dict[str, Param]:
    return {
        "phases": Param("intrange", [1, 1], "number of phases (1: LagrangeBench's)", low=1,
                        high=8),
        "densities": Param("range", [dens, dens], "rest density of each phase", "kg/m^3",
                           low=1.0),
        "kinematic_viscosity": Param("range", [nu, nu], "kinematic viscosity of each phase "
                                     "(Morris laminar viscosity)", "m^2/s", low=0.0),
        "Cm": Param("logrange", [0.0, 0.0], "separation coefficient (paper Eq. 7)", "s",
                    low=0.0),
        "Dm": Param("logrange", [0.0, 0.0], "diffusion coefficient (paper Eq. 7)", "m^2/s",
                    low=0.0),
        "jitter": Param("range", [0.05, 0.05], "initial displacement of each particle from "
                        "the lattice / spacing (uniform per axis)", low=0.0, high=0.25),
    }


def _lattice(ext: np.ndarray, s: float) -> np.ndarray:
    """Cell-centred lattice points [n, D] of the box [0, ext) at spacing s."""
    return tm.scenes.lattice_block(np.zeros(len(ext)), ext, s)


def _jitter(rng: np.random.Generator, x: np.ndarray, s: float, amount: float,
            lo: np.ndarray, hi: np.ndarray, periodic: tuple) -> np.ndarray:
    """x displaced by amount * s (uniform per axis), wrapped along the periodic axes and
    kept inside [lo, hi] along the others."""
    if amount <= 0:
        return x
    y = x + amount * s * rng.uniform(-1.0, 1.0, x.shape)
    for k, p in enumerate(periodic):
        if p:
            y[:, k] = lo[k] + np.mod(y[:, k] - lo[k], hi[k] - lo[k])
        else:
            y[:, k] = np.clip(y[:, k], lo[k] + 0.25 * s, hi[k] - 0.25 * s)
    return y


def _phases(rng: np.random.Generator, p: dict, coord: np.ndarray, length: float
            ) -> tuple[int, np.ndarray, list[float], list[float]]:
    """(K, alpha [n, K], densities, kinematic viscosities): K equal bands of ``coord``
    over [0, length) (K = 1: all phase 0)."""
    K = _int(rng, p["phases"])
    dens = [_u(rng, p["densities"]) for _ in range(K)]
    nus = [_u(rng, p["kinematic_viscosity"]) for _ in range(K)]
    band = np.minimum((coord / length * K).astype(int), K - 1)
    return K, np.eye(K)[band], dens, nus


def _mix(sim: dict, p: dict, rng: np.random.Generator) -> dict[str, Any]:
    return {"mixture": sim["mixture"], "Cm": _logu(rng, p["Cm"]), "Dm": _logu(rng, p["Dm"])}


def _dt_check(sim: dict, nus: list[float]) -> None:
    s, dt = float(sim["spacing"]), float(sim["dt"])
    if max(nus) > 0 and dt > tm.scene.MORRIS_DT_FACTOR * s * s / max(nus):
        raise tm.SceneError(f"simulation.dt={dt:g} s is above the laminar viscosity's limit "
                            f"{tm.scene.MORRIS_DT_FACTOR} spacing^2 / nu = "
                            f"{tm.scene.MORRIS_DT_FACTOR * s * s / max(nus):.3g} s")


def _physics(reynolds: float, nus: list[float], length: float, speed: float,
             periodic: tuple, **more: Any) -> dict[str, Any]:
    return {"reynolds": reynolds, "kinematic_viscosity": nus, "reference_length": length,
            "reference_velocity": speed, "periodic": [bool(q) for q in periodic],
            "source": LB, **more}


class TaylorGreen(Family):
    name = "taylor_green"
    doc = ("LagrangeBench's Taylor-Green vortex (tgv2d: [0, 1)^2, u = -cos(2 pi x) "
           "sin(2 pi y), v = sin(2 pi x) cos(2 pi y), Re 100; tgv3d: [0, 2 pi)^3, u = sin x "
           "cos y cos z, v = -cos x sin y cos z, w = 0, Re 50), fully periodic, decaying; "
           "the field shifted by a random offset.")
    params = {
        **_phase_params(0.01),
        "length": Param("number", 0.0, "box edge [m]; 0: LagrangeBench's (1 in 2D, 2 pi "
                        "in 3D)", "m"),
        "speed": Param("number", 1.0, "velocity amplitude U", "m/s"),
        "offset": Param("range", [0.0, 1.0], "shift of the vortex field / box edge (per "
                        "axis, uniform)", low=0.0, high=1.0),
    }

    def build(self, rng, sim, p):
        s, D = float(sim["spacing"]), int(sim["dim"])
        L = p["length"] or (1.0 if D == 2 else 2.0 * math.pi)
        U = p["speed"]
        lo, hi = np.zeros(D), np.full(D, L)
        per = (True,) * D
        x = _jitter(rng, _lattice(hi, s), s, _u(rng, p["jitter"]), lo, hi, per)
        off = np.array([_u(rng, p["offset"]) * L for _ in range(D)])
        K, alpha, dens, nus = _phases(rng, p, np.mod(x[:, 0] - off[0], L), L)
        _dt_check(sim, nus)
        q = x - off
        if D == 2:
            k = 2.0 * math.pi / L
            v = np.stack([-U * np.cos(k * q[:, 0]) * np.sin(k * q[:, 1]),
                          U * np.sin(k * q[:, 0]) * np.cos(k * q[:, 1])], 1)
            lref = L  # LagrangeBench: Re = U L / nu = 1 / 0.01
        else:
            k = 2.0 * math.pi / L
            cz = np.cos(k * q[:, 2])
            v = np.stack([U * np.sin(k * q[:, 0]) * np.cos(k * q[:, 1]) * cz,
                          -U * np.cos(k * q[:, 0]) * np.sin(k * q[:, 1]) * cz,
                          np.zeros(len(q))], 1)
            lref = L / (2.0 * math.pi)  # LagrangeBench: Re = U / (k nu) = 1 / 0.02
        scene = tm.Scene(
            dim=D, densities=tuple(dens), spacing=s, dt=float(sim["dt"]),
            domain=(tuple(lo), tuple(hi)), initial_x=x, initial_alpha=alpha,
            solver=sim["solver"], negative_pressure=sim["solver"] == "wcsph",
            viscosity_model="morris", kinematic_viscosity=tuple(nus), gravity=(0.0,) * D,
            speed_scale=U, support_factor=float(sim["support_factor"]), periodic=per,
            name=self.name, **_mix(sim, p, rng))
        phys = _physics(U * lref / nus[0], nus, lref, U, per,
                        decay_rate_kinetic_energy=2.0 * nus[0] * (k * k) * D)
        params = {"phases": K, "densities": dens, "box": L, "speed": U,
                  "offset": off.tolist(), "physics": phys}
        return Sample(scene=scene, wall_x=np.zeros((0, D)), params=params,
                      initial_velocity=v, physics=phys)


class ReversePoiseuille(Family):
    name = "reverse_poiseuille"
    doc = ("LagrangeBench's reverse Poiseuille flow (rpf2d: [0, 1) x [0, 2), rpf3d: "
           "[0, 1) x [0, 2) x [0, 0.5)), fully periodic, from rest, driven by the body force "
           "a_x = +F for y <= 1, -F above (torchmix.BandForce), Re 10 (nu = 0.1, F = 1).")
    params = {
        **_phase_params(0.1),
        "force": Param("number", 1.0, "body acceleration F along x", "m/s^2"),
    }

    def build(self, rng, sim, p):
        s, D = float(sim["spacing"]), int(sim["dim"])
        ext = np.array([1.0, 2.0] + ([0.5] if D == 3 else []))
        lo = np.zeros(D)
        per = (True,) * D
        x = _jitter(rng, _lattice(ext, s), s, _u(rng, p["jitter"]), lo, ext, per)
        K, alpha, dens, nus = _phases(rng, p, x[:, 0], 1.0)
        _dt_check(sim, nus)
        F = p["force"]
        acc = (F,) + (0.0,) * (D - 1)
        umax = F / (8.0 * min(nus)) if min(nus) > 0 else F  # each band's laminar profile
        scene = tm.Scene(
            dim=D, densities=tuple(dens), spacing=s, dt=float(sim["dt"]),
            domain=(tuple(lo), tuple(ext)), initial_x=x, initial_alpha=alpha,
            solver=sim["solver"], negative_pressure=sim["solver"] == "wcsph",
            viscosity_model="morris", kinematic_viscosity=tuple(nus), gravity=(0.0,) * D,
            body_force=tm.BandForce(acc, axis=1, at=1.0), speed_scale=max(umax, 1.0),
            support_factor=float(sim["support_factor"]), periodic=per, name=self.name,
            **_mix(sim, p, rng))
        phys = _physics(1.0 * 1.0 / nus[0], nus, 1.0, 1.0, per,
                        body_force={"acceleration": list(acc), "axis": 1, "at": 1.0,
                                    "rule": "+acceleration where y <= at, - above"},
                        laminar_u_max=F / (8.0 * nus[0]) if nus[0] > 0 else None)
        params = {"phases": K, "densities": dens, "box": ext.tolist(), "force": F,
                  "physics": phys}
        return Sample(scene=scene, wall_x=np.zeros((0, D)), params=params, physics=phys)


class Cavity(Family):
    name = "cavity"
    doc = ("LagrangeBench's lid-driven cavity (ldc2d: [0, 1]^2; ldc3d: [0, 1]^2 x [0, 0.5) "
           "periodic along z): fluid at rest, no-slip walls, the lid (y = 1) sliding at U = 1 "
           "along x, Re 100 (nu = 0.01). The lid's particles are stored as moving walls "
           "(particle type 2), the other walls as type 1.")
    params = {
        **_phase_params(0.01),
        "lid_speed": Param("number", 1.0, "lid velocity along x", "m/s"),
    }

    def build(self, rng, sim, p):
        s, D = float(sim["spacing"]), int(sim["dim"])
        sf = float(sim["support_factor"])
        U = p["lid_speed"]
        ext = np.array([1.0, 1.0] + ([0.5] if D == 3 else []))
        per = (False, False) + ((True,) if D == 3 else ())
        lo = np.zeros(D)
        x = _jitter(rng, _lattice(ext, s), s, _u(rng, p["jitter"]), lo, ext, per)
        K, alpha, dens, nus = _phases(rng, p, x[:, 1], 1.0)
        _dt_check(sim, nus)
        depth = 0.5 if D == 3 else None
        walls = tm.scenes.cavity_walls(1.0, s, U, depth, sf)
        pad = 2.5 * s
        dom_lo = [-pad, -pad] + ([0.0] if D == 3 else [])
        dom_hi = [1.0 + pad, 1.0 + pad] + ([0.5] if D == 3 else [])
        scene = tm.Scene(
            dim=D, densities=tuple(dens), spacing=s, dt=float(sim["dt"]),
            domain=(tuple(dom_lo), tuple(dom_hi)), initial_x=x, initial_alpha=alpha,
            boundary=walls, solver=sim["solver"], viscosity_model="morris",
            kinematic_viscosity=tuple(nus), no_slip="surface", gravity=(0.0,) * D,
            speed_scale=U, support_factor=sf, periodic=per, name=self.name,
            **_mix(sim, p, rng))
        wl = int(sim.get("wall_layers", 1))
        store = tm.scenes.cavity_walls(1.0, s, U, depth, sf, layers=max(wl, 1)) \
            if 0 < wl < 2 else walls
        lid = store.velocity[:, 0] != 0
        wall_x = store.x[~lid] if wl > 0 else np.zeros((0, D))
        moving = (store.x[lid], store.velocity[lid]) if wl > 0 else None
        phys = _physics(U * 1.0 / nus[0], nus, 1.0, U, per,
                        lid_velocity=[U] + [0.0] * (D - 1), no_slip="surface")
        params = {"phases": K, "densities": dens, "box": ext.tolist(), "lid_speed": U,
                  "physics": phys}
        return Sample(scene=scene, wall_x=wall_x, params=params, physics=phys,
                      moving_wall=moving)


class LBDamBreak(Family):
    name = "lb_dam_break"
    doc = ("LagrangeBench's dam break (dam2d, after Colagrossi 2003): a water column 2 x 1 "
           "at the left of a closed box 5.366 x 2, released at t = 0 under g = 1 (u_ref = "
           "sqrt(2 g H) = 1.41), nu = 5e-5. More phases: side-by-side pillars.")
    params = {
        **_phase_params(5e-5),
        "column": Param("vector", [[2.0, 2.0], [0.2, 0.2], [1.0, 1.0]],
                        "water column size (x, (z,) y)", "m", low=0.0),
        "container": Param("vector", [[5.366, 5.366], [0.2, 0.2], [2.0, 2.0]],
                           "inner box size", "m", low=0.0),
        "gravity": Param("number", 1.0, "gravity magnitude (down the last axis)", "m/s^2"),
    }

    def build(self, rng, sim, p):
        s, D = float(sim["spacing"]), int(sim["dim"])
        sf = float(sim["support_factor"])
        box = np.array([max(4, round(_u(rng, r) / s)) for r in p["container"]]) * s
        col = np.array([max(1, round(_u(rng, r) / s)) for r in p["column"]]) * s
        if np.any(col > box):
            raise tm.SceneError("lb_dam_break: column must fit inside container")
        lo = np.zeros(D)
        x = _jitter(rng, _lattice(col, s), s, _u(rng, p["jitter"]), lo, col, (False,) * D)
        K, alpha, dens, nus = _phases(rng, p, x[:, 0], float(col[0]))
        _dt_check(sim, nus)
        g = p["gravity"]
        H = float(col[-1])
        uref = math.sqrt(2.0 * g * H)
        walls = tm.scenes.box_boundary(lo, box, s, sf)
        wl = int(sim.get("wall_layers", 1))
        wall_x = (np.zeros((0, D)) if wl <= 0 else walls.x if wl >= 2
                  else tm.scenes.box_boundary(lo, box, s, sf, layers=wl).x)
        pad = 2.5 * s
        scene = tm.Scene(
            dim=D, densities=tuple(dens), spacing=s, dt=float(sim["dt"]),
            domain=(tuple(lo - pad), tuple(box + pad)), initial_x=x, initial_alpha=alpha,
            boundary=walls, solver=sim["solver"], viscosity_model="morris",
            kinematic_viscosity=tuple(nus), gravity=(0.0,) * (D - 1) + (-g,),
            speed_scale=2.0 * math.sqrt(g * H), support_factor=sf, name=self.name,
            **_mix(sim, p, rng))
        phys = _physics(uref * H / nus[0] if nus[0] > 0 else math.inf, nus, H, uref,
                        (False,) * D, gravity=[0.0] * (D - 1) + [-g])
        params = {"phases": K, "densities": dens, "container": box.tolist(),
                  "column": col.tolist(), "physics": phys}
        return Sample(scene=scene, wall_x=np.asarray(wall_x), params=params, physics=phys)


BENCHMARK_FAMILIES = (TaylorGreen(), ReversePoiseuille(), Cavity(), LBDamBreak())
