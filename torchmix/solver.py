"""The time step: orchestrates the Warp kernels in the order of the paper's Algorithms.

One step (DFSPH, divergence-free mixture model), all on the device of the state:

1. neighbours (fluid-fluid and fluid-boundary lists, hash grid rebuilt every step)
2. mixture properties rho0, gamma (Eq. 5-6); density (Eq. 11); DFSPH factor
3. divergence solve: make v(t) divergence free (DFSPH; at the start of the step so
   one neighbour search serves the whole step)
4. non-pressure accelerations: gravity, viscosity (Eq. 13), div tau_Dm (Eq. 12) and
   M_m (Eq. 9) from the acceleration of the previous step
5. density solve on the predicted velocity (gamma on the pressure acceleration),
   warm-started from ``State.kappa`` when ``Scene.warm_start`` is on
6. advect: x(t+dt) = x(t) + dt v(t+dt)
7. phase step (Algorithm 2): a = (v(t+dt) - v(t)) / dt, drift velocities (Eq. 7),
   pairwise fluxes (Eq. 15) with the negative-fraction guard, clamp and renormalise

The phase step uses the neighbour lists and densities of the start of the step.
Host synchronisation happens only where the pressure solvers test convergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import warp as wp

from . import ops
from .kernels import density as k_density
from .kernels import dfsph as k_dfsph
from .kernels import forces as k_forces
from .kernels import iisph as k_iisph
from .kernels import mixture as k_mixture
from .kernels import neighbors as k_nbr
from .kernels import wcsph as k_wcsph
from .scene import Scene, check_memory, cubic_spline_sigma
from .state import State, require_state

__all__ = ["step", "rollout", "Simulator", "SimulationError", "Solver", "Params"]


class SimulationError(RuntimeError):
    """The simulation became invalid (NaN, particles escaped, neighbour overflow)."""


@dataclass(frozen=True)
class Params:
    """Physical parameters read at every step (so a Simulator can change them).

    Tensors on the solver's device and dtype, differentiable when they come from a
    :class:`Simulator`: ``densities`` [K] kg/m^3, ``Cm`` [1] s, ``Dm`` [1] m^2/s,
    ``viscosity`` [1] (dimensionless) and ``gravity`` [1, 3] m/s^2 (zero-padded to 3).
    """

    densities: torch.Tensor
    Cm: torch.Tensor
    Dm: torch.Tensor
    viscosity: torch.Tensor
    gravity: torch.Tensor

    @staticmethod
    def make(densities: Any, Cm: Any, Dm: Any, viscosity: Any, gravity: Any,
             device: torch.device, dtype: torch.dtype) -> Params:
        """Params from numbers or tensors; tensor inputs keep their autograd history."""
        def cv(val: Any) -> torch.Tensor:
            if isinstance(val, torch.Tensor):
                return val.to(device=device, dtype=dtype)
            return torch.as_tensor(val, dtype=dtype, device=device)

        g = cv(gravity).reshape(-1)
        g = torch.nn.functional.pad(g, (0, 3 - g.shape[0])).reshape(1, 3)
        return Params(cv(densities).reshape(-1).contiguous(), cv(Cm).reshape(1),
                      cv(Dm).reshape(1), cv(viscosity).reshape(1), g.contiguous())

    @staticmethod
    def from_scene(scene: Scene, device: torch.device, dtype: torch.dtype) -> Params:
        return Params.make(scene.densities, scene.Cm, scene.Dm, scene.viscosity,
                           scene.gravity, device, dtype)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.densities, self.Cm, self.Dm, self.viscosity, self.gravity)


WARM_START_SCALE = 0.5
"""Fraction of the previous step's stiffness a warm-started DFSPH density solve starts
from, where the fluid is compressed (as in SPlisHSPlasH's DFSPH). The Jacobi iterations
only add pressure, so an overshoot is never taken back: the full value (1.0) left the
fluid expanded and needed more divergence iterations in a 2D dam break, 0.5 halved the
density iterations at the accuracy of the cold solve."""

PRESSURE_GRADIENTS = ("unrolled", "recompute")
"""How a pressure solve is differentiated (see :meth:`Solver.step`)."""


def _vec3(values: tuple[float, ...]) -> tuple[float, float, float]:
    v = tuple(float(c) for c in values) + (0.0,) * (3 - len(values))
    return v[:3]


class _Step:
    """Per-step launch context: active rows, whether autograd records, the stream.

    ``new(name)`` is where an op writes: the solver's preallocated buffer on the fast
    path, a new zero tensor (shaped like the buffer) when recording for autograd, so
    that nothing autograd saved is written again. ``iterations`` holds the pressure
    iteration counts of the step, replayed exactly when a checkpoint recomputes it.
    """

    def __init__(self, solver: Solver, n: int, grad: bool, pressure_gradient: str,
                 iterations: dict | None = None) -> None:
        self.s, self.n, self.grad = solver, n, grad
        self.pressure_gradient = pressure_gradient
        self.iterations = {} if iterations is None else iterations
        self.stream = ops.warp_stream(solver.device)

    def op(self, kernel, inputs: list, outputs: list) -> tuple:
        return ops.launch(kernel, self.n, inputs, outputs, stream=self.stream,
                          device=self.s.wp_device)

    def new(self, name: str) -> torch.Tensor:
        buf = self.s._t[name]
        return torch.zeros_like(buf) if self.grad else buf


class Solver:
    """Owns the preallocated buffers of one scene on one device and dtype.

    Buffers are allocated once; a step without gradients allocates only its output
    tensors. A step that records gradients allocates every intermediate afresh.
    """

    def __init__(self, scene: Scene, device: torch.device, dtype: torch.dtype) -> None:
        check_memory(scene, device, dtype)
        self.scene = scene
        self.device = device
        self.dtype = dtype
        self.wp_device = wp.device_from_torch(device)
        f64 = dtype == torch.float64
        self.s = wp.float64 if f64 else wp.float32
        pick = (lambda m: m.F64) if f64 else (lambda m: m.F32)
        self.kn, self.kd = pick(k_nbr), pick(k_density)
        self.kp, self.kf, self.km = pick(k_dfsph), pick(k_forces), pick(k_mixture)
        self.ki, self.kw = pick(k_iisph), pick(k_wcsph)
        self.V = wp.types.vector(3, self.s)
        self.M = self.km.M
        N, K, D = scene.capacity, scene.phase_count, scene.dim
        Nb = scene.boundary_count
        self.N, self.K, self.D, self.Nb = N, K, D, Nb
        self.h = scene.h
        self.sigma = cubic_spline_sigma(D, self.h)
        self.V0 = scene.rest_volume
        lo, hi = scene.domain
        self.lo, self.hi = _vec3(lo), _vec3(hi)
        if D == 2:  # the plane z = 0
            self.lo = (self.lo[0], self.lo[1], -self.h)
            self.hi = (self.hi[0], self.hi[1], self.h)

        def buf(*shape, dt=dtype):
            return torch.zeros(shape, dtype=dt, device=device)

        t = self._t = {}
        for name in ("x", "v", "accel", "v_div", "v_star", "x_new", "accel_new", "a_p",
                     "wall"):
            t[name] = buf(N, 3)
        t["alpha"] = buf(N, K)
        t["alpha_new"] = buf(N, K)
        for name in ("rho0", "gamma", "rho_hat", "factor", "kappa", "kappa2", "rho_adv",
                     "kappa_sum"):
            t[name] = buf(N)
        t["tau"] = buf(N, 3, 3)
        t["grad_alpha"] = buf(N, K, 3)
        t["drift"] = buf(N, K, 3)
        t["nbr"] = buf(N, scene.max_neighbors, dt=torch.int32)
        t["count"] = buf(N, dt=torch.int32)
        t["bnbr"] = buf(N, scene.max_boundary_neighbors, dt=torch.int32)
        t["bcount"] = buf(N, dt=torch.int32)
        t["health"] = buf(k_nbr.HEALTH_SIZE, dt=torch.int32)
        t["err"] = buf(N)
        t["guard"] = buf(1, dt=torch.int32)
        t["xf"] = buf(N, 3, dt=torch.float32)
        xb = torch.zeros(Nb, 3, dtype=dtype, device=device)
        vb = torch.zeros(Nb, 3, dtype=dtype, device=device)
        t["xb"], t["vb"] = xb, vb
        self._set_boundary(torch.zeros((), dtype=torch.float64, device=device))
        vols = [scene.boundary.volume] + [b.volume for b in scene.bodies]
        t["vol_b"] = torch.as_tensor(
            np.concatenate(vols), dtype=dtype, device=device
        ).contiguous()
        t["xbf"] = xb.float().contiguous()

        V, M = self.V, self.M
        vec_names = ("x", "v", "accel", "v_div", "v_star", "x_new", "accel_new", "a_p", "xb",
                     "vb", "drift", "grad_alpha")
        w = self._w = {}
        for name, tensor in t.items():
            if name in vec_names:
                w[name] = ops.cache_view(tensor, V)
            elif name in ("xf", "xbf"):
                w[name] = ops.cache_view(tensor, wp.vec3)
            elif name == "tau":
                w[name] = ops.cache_view(tensor, M)
            else:
                w[name] = ops.cache_view(tensor, wp.dtype_from_torch(tensor.dtype))
        self._params0 = Params.from_scene(scene, device, dtype)
        for p in self._params0.tensors():
            ops.cache_view(p, V if p.dim() == 2 else self.s)
        self._nu_scale = self.h * float(scene.sound_speed)
        self._nu0 = self._params0.viscosity * self._nu_scale
        ops.cache_view(self._nu0, self.s)
        dims = (128, 128, 128) if D == 3 else (256, 256, 1)
        self.grid = wp.HashGrid(*dims, device=self.wp_device)
        self.bgrid = None
        if Nb:
            self.bgrid = wp.HashGrid(*dims, device=self.wp_device)
            self.bgrid.build(w["xbf"], float(self.h))
        self.mixture = scene.mixture if K > 1 else "none"
        self.use_mixture = int(self.mixture != "none")

    def _set_boundary(self, time: torch.Tensor) -> None:
        """Boundary positions and velocities at ``time``: static walls, then bodies."""
        x, v, _ = self.scene.boundary_state(time, self.device, self.dtype)
        self._t["xb"][:, : self.D] = x
        self._t["vb"][:, : self.D] = v

    # -- helpers ------------------------------------------------------------------
    def _launch(self, kernel, dim, inputs) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.wp_device)

    def _stream_scope(self):
        if self.device.type == "cuda":
            return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.device)))
        return wp.ScopedDevice(self.wp_device)

    def _pad(self, c: _Step, name: str, src: torch.Tensor) -> torch.Tensor:
        """``src`` [N, D] as [N, 3] (z = 0 in 2D): the buffer ``name``, or a new tensor."""
        if c.grad:
            if self.D == 3:
                return src.contiguous()
            return torch.nn.functional.pad(src, (0, 3 - self.D))
        buf = self._t[name]
        with torch.no_grad():
            buf[:, : self.D] = src
        return buf

    def _export(self, c: _Step, t: torch.Tensor) -> torch.Tensor:
        """[N, 3] -> the [N, D] tensor of the returned State (never a solver buffer)."""
        if c.grad:
            return t[:, : self.D].contiguous()
        return t[:, : self.D].clone()

    def _pass_rows(self, c: _Step, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        """``new`` with rows [n:] taken from ``old`` (out of place when recording: the
        ops of the step saved ``new``)."""
        if c.grad:
            return torch.cat((new[: c.n], old[c.n:]))
        new[c.n:] = old[c.n:]
        return new

    def _check_health(self) -> None:
        nonfinite_, outside, f_over, b_over = (
            self._t["health"][k_nbr.HEALTH_NONFINITE],
            self._t["health"][k_nbr.HEALTH_OUTSIDE],
            self._t["health"][k_nbr.HEALTH_FLUID_OVERFLOW],
            self._t["health"][k_nbr.HEALTH_BOUNDARY_OVERFLOW],
        )
        vals = [int(v) for v in (nonfinite_, outside, f_over, b_over)]
        if vals[0]:
            raise SimulationError(
                f"{vals[0]} particles have non-finite positions: the simulation blew up; "
                "reduce Scene.dt or raise Scene.viscosity"
            )
        if vals[1]:
            raise SimulationError(
                f"{vals[1]} particles left the domain {self.scene.domain}; close the "
                "container, enlarge Scene.domain or reduce Scene.dt"
            )
        if vals[2] or vals[3]:
            which = "max_neighbors" if vals[2] else "max_boundary_neighbors"
            raise SimulationError(
                f"neighbour lists overflowed for {vals[2] + vals[3]} particles; raise "
                f"Scene.{which} (now {getattr(self.scene, which)})"
            )

    def _neighbors(self, c: _Step, x: torch.Tensor, xb: torch.Tensor) -> tuple:
        """Fluid and boundary neighbour lists of ``x`` (no gradient: indices)."""
        t, w, h, N = self._t, self._w, self.h, c.n
        if c.grad:  # saved by the ops of this step; the next step must not overwrite them
            nbr, count = torch.empty_like(t["nbr"]), torch.zeros_like(t["count"])
            bnbr, bcount = torch.empty_like(t["bnbr"]), torch.zeros_like(t["bcount"])
        else:
            nbr, count, bnbr, bcount = t["nbr"], t["count"], t["bnbr"], t["bcount"]
        with torch.no_grad():
            c.op(self.kn.to_vec3f, [x], [t["xf"]])
            self.grid.build(w["xf"][:N] if N < self.N else w["xf"], float(h))
            c.op(self.kn.neighbor_list, [
                self.grid.id, x, x, h, 1, k_nbr.HEALTH_FLUID_OVERFLOW,
            ], [nbr, count, t["health"]])
            if self.bgrid is not None:
                c.op(self.kn.neighbor_list, [
                    self.bgrid.id, x, xb, h, 0, k_nbr.HEALTH_BOUNDARY_OVERFLOW,
                ], [bnbr, bcount, t["health"]])
            elif not c.grad:
                bcount.zero_()
        return nbr, count, bnbr, bcount

    def _pressure_solve(self, c: _Step, v: torch.Tensor, out_name: str, divergence: bool,
                        g: dict, warm: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, int, float, torch.Tensor | None]:
        """DFSPH Jacobi iterations from velocity ``v``; returns (v, iterations, error,
        stiffness).

        Fast path: iterations update the buffer ``out_name`` in place. Recording: each
        iteration writes a new velocity tensor (``unrolled``), or the whole solve is a
        checkpoint recomputed in backward with the same iteration count (``recompute``).
        With ``Scene.warm_start`` the density solve starts from ``warm`` [N] (the
        previous step's stiffness, :attr:`State.kappa`, or None: cold) and returns the
        stiffness it accumulated [N] (the buffer ``kappa_sum`` on the fast path, a new
        tensor that carries the gradient when recording); else the stiffness is None.
        """
        key = "divergence" if divergence else "density"
        if not (c.grad and c.pressure_gradient == "recompute"):
            return self._jacobi(c, v, out_name, divergence, g, key, warm)
        names = ("x", "rho_hat", "factor", "rho0", "gamma", "xb", "vb", "wall")

        def solve(v_in, warm_in, *tensors):
            inner = _Step(self, c.n, True, "unrolled", c.iterations)
            out = self._jacobi(inner, v_in, out_name, divergence,
                               {**g, **dict(zip(names, tensors, strict=True))}, key, warm_in)
            return out[0], out[3]

        out, ksum = torch.utils.checkpoint.checkpoint(
            solve, v, warm, *[g[k] for k in names], use_reentrant=False)
        return out, *c.iterations[key], ksum

    def _jacobi(self, c: _Step, v: torch.Tensor, out_name: str, divergence: bool, g: dict,
                key: str, warm: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, int, float, torch.Tensor | None]:
        sc, N = self.scene, c.n
        tol = sc.tol_divergence if divergence else sc.tol_density
        min_it = 1 if divergence else sc.min_iterations
        fixed = c.iterations.get(key)
        it, err = 0, 0.0
        ksum = None  # the accumulated stiffness (warm start + every applied kappa)
        # Only the density solve is warm-started: the divergence solve stops after its
        # one required iteration almost always, and a warm start of it (tried) left
        # stale pressure on splashing particles that blew up a 2D dam break.
        if sc.warm_start and not divergence:
            ksum = c.new("kappa_sum")
            if not c.grad:
                ksum.zero_()
            if warm is not None:
                # where the fluid is compressed now (a mask: no gradient), the previous
                # stiffness, scaled; then one pressure update with it
                with torch.no_grad():
                    _, e0 = c.op(self.kp.kappa, [
                        g["x"], v, g["nbr"], g["count"], g["xb"], g["vb"], g["bnbr"],
                        g["bcount"], g["vol_b"], g["rho_hat"], g["factor"], self.V0, self.h,
                        self.sigma, sc.dt, 0,
                    ], [c.new("kappa"), c.new("err")])
                (ksum,) = c.op(self.kp.warm_kappa, [warm, e0, WARM_START_SCALE], [ksum])
                (v,) = c.op(self.kp.apply_pressure, [
                    g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"], ksum,
                    self.V0, self.h, self.sigma, sc.dt, v,
                ], [c.new(out_name)])
        while True:
            kappa, err_t = c.op(self.kp.kappa, [
                g["x"], v, g["nbr"], g["count"], g["xb"], g["vb"], g["bnbr"], g["bcount"],
                g["vol_b"], g["rho_hat"], g["factor"], self.V0, self.h, self.sigma,
                sc.dt, int(divergence),
            ], [c.new("kappa"), c.new("err")])
            if fixed is None:
                # the one host sync per iteration
                err = float(err_t[:N].detach().sum().item()) / max(N, 1)
                if not math.isfinite(err):
                    raise SimulationError(
                        "the pressure solve produced non-finite values; reduce Scene.dt"
                    )
                if (it >= min_it and err <= tol) or it >= sc.max_iterations:
                    break
            elif it >= fixed[0]:
                it, err = fixed
                break
            (v,) = c.op(self.kp.apply_pressure, [
                g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"], kappa,
                self.V0, self.h, self.sigma, sc.dt, v,
            ], [c.new(out_name)])
            if ksum is not None:
                if c.grad:  # out of place: the ops saved ksum; rows >= N are zero
                    ksum = ksum + kappa
                else:
                    ksum[:N].add_(kappa[:N])
            it += 1
        if ksum is not None and not c.grad:
            ksum[N:].zero_()
        c.iterations[key] = (it, err)
        return v, it, err, ksum

    def _iisph_solve(self, c: _Step, v_star: torch.Tensor, g: dict
                     ) -> tuple[torch.Tensor, int, float]:
        """IISPH on v_star (Algorithm 1): relaxed Jacobi on kappa, then v += dt a^p."""
        sc, N, dt = self.scene, c.n, self.scene.dt
        geo = [g["x"], g["nbr"], g["count"], g["xb"], g["bnbr"], g["bcount"], g["vol_b"]]
        rho_adv, kappa = c.op(self.ki.advected_density, [
            g["x"], v_star, g["nbr"], g["count"], g["xb"], g["vb"], g["bnbr"], g["bcount"],
            g["vol_b"], g["rho_hat"], self.V0, self.h, self.sigma, dt,
        ], [c.new("rho_adv"), c.new("kappa")])
        k_b = "kappa2"
        fixed = c.iterations.get("density")
        it, err = 0, 0.0
        while True:
            (a_p,) = c.op(self.kp.pressure_accel, [
                g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"], kappa,
                self.V0, self.h, self.sigma,
            ], [c.new("a_p")])
            kappa_next, err_t = c.op(self.ki.jacobi, geo + [
                a_p, rho_adv, g["factor"], kappa, self.V0, self.h, self.sigma, dt,
                sc.iisph_omega,
            ], [c.new(k_b), c.new("err")])
            if fixed is None:
                err = float(err_t[:N].detach().sum().item()) / max(N, 1)
                if not math.isfinite(err):
                    raise SimulationError("IISPH produced non-finite values; reduce Scene.dt")
                if (it >= sc.min_iterations and err <= sc.tol_density) or it >= sc.max_iterations:
                    break
            elif it >= fixed[0]:
                it, err = fixed
                break
            kappa, k_b = kappa_next, ("kappa" if k_b == "kappa2" else "kappa2")
            it += 1
        c.iterations["density"] = (it, err)
        if c.grad:
            return v_star + dt * a_p, it, err
        v_star[:N].add_(a_p[:N], alpha=dt)
        return v_star, it, err

    def _wcsph_pressure(self, c: _Step, v_star: torch.Tensor, g: dict
                        ) -> tuple[torch.Tensor, int, float]:
        """WCSPH: kappa from the Tait equation at x(t), then v_star += dt a^p."""
        N = c.n
        c2 = self.scene.wcsph_sound_speed ** 2
        kappa, err_t = c.op(self.kw.tait_kappa, [g["rho_hat"], g["rho0"], c2],
                            [c.new("kappa"), c.new("err")])
        (v,) = c.op(self.kp.apply_pressure, [
            g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"], kappa, self.V0,
            self.h, self.sigma, self.scene.dt, v_star,
        ], [c.new("v_star")])
        return v, 0, float(err_t[:N].detach().sum().item()) / max(N, 1)

    # -- the step -----------------------------------------------------------------
    def step(self, state: State, params: Params | None = None, *,
             pressure_gradient: str = "unrolled", _iterations: dict | None = None) -> State:
        """One time step. Records for autograd when grad mode is on and any state
        tensor or parameter requires grad; then every intermediate is a new tensor.

        ``pressure_gradient``: ``"unrolled"`` keeps every pressure iteration for
        backward; ``"recompute"`` keeps none and re-runs the solve (same iteration
        count) during backward.
        """
        if pressure_gradient not in PRESSURE_GRADIENTS:
            raise ValueError(f"pressure_gradient must be one of {PRESSURE_GRADIENTS}, "
                             f"got {pressure_gradient!r}")
        sc, t = self.scene, self._t
        N = self.n = state.active_count  # kernels run over the active rows only
        h, sigma, V0, dt = self.h, self.sigma, self.V0, sc.dt
        p = self._params0 if params is None else params
        grad = torch.is_grad_enabled() and any(
            u is not None and u.requires_grad
            for u in (state.x, state.v, state.alpha, state.accel, state.kappa, *p.tensors())
        )
        c = _Step(self, N, grad, pressure_gradient, _iterations)
        nu = self._nu0 if p is self._params0 else p.viscosity * self._nu_scale
        dfmm = self.mixture == "dfmm"
        with self._stream_scope():
            x = self._pad(c, "x", state.x)
            v = self._pad(c, "v", state.v)
            accel = self._pad(c, "accel", state.accel)
            if grad:
                alpha = state.alpha.contiguous()
            else:
                alpha = t["alpha"]
                alpha.copy_(state.alpha)
            t["health"].zero_()
            t["guard"].zero_()
            xb, vb = t["xb"], t["vb"]
            if sc.bodies:  # moving boundaries: place them at time t, rebuild their grid
                with torch.no_grad():
                    self._set_boundary(state.t)
                    t["xbf"].copy_(t["xb"])
                self.bgrid.build(self._w["xbf"], float(h))
                if grad:
                    xb, vb = xb.clone(), vb.clone()
            # 1. neighbours
            nbr, count, bnbr, bcount = self._neighbors(c, x, xb)
            g = dict(x=x, nbr=nbr, count=count, xb=xb, vb=vb, bnbr=bnbr, bcount=bcount,
                     vol_b=t["vol_b"])
            geo = [x, nbr, count, xb, bnbr, bcount, t["vol_b"]]
            # 2. mixture properties, density, DFSPH factor
            rho0, gamma = c.op(self.kd.mixture_props, [alpha, p.densities, int(dfmm)],
                               [c.new("rho0"), c.new("gamma")])
            rho_hat, _ = c.op(self.kd.density, geo + [
                V0, h, sigma, self.V(*self.lo), self.V(*self.hi),
            ], [c.new("rho_hat"), t["health"]])
            self._check_health()
            # the walls' pressure term per unit stiffness (rho_b B), once per step
            (wall,) = c.op(self.kp.wall_term, geo + [rho0, h, sigma], [c.new("wall")])
            g.update(rho0=rho0, gamma=gamma, rho_hat=rho_hat, factor=t["factor"], wall=wall)
            solver = sc.solver
            if solver in ("dfsph", "iisph"):
                (g["factor"],) = c.op(self.kp.factor, geo + [wall, rho0, gamma, V0, h, sigma],
                                      [c.new("factor")])
            # 3. divergence solve (DFSPH): v(t) made divergence free
            v_div, it_div, err_div, kappa_out = v, 0, 0.0, None
            if solver == "dfsph":
                v_div, it_div, err_div, _ = self._pressure_solve(c, v, "v_div", True, g)
            # 4. non-pressure accelerations -> predicted velocity
            tau = t["tau"]
            if dfmm:
                (tau,) = c.op(self.km.drift_stress, [
                    alpha, accel, rho0, p.densities, p.gravity, p.Cm,
                ], [c.new("tau")])
            elif self.mixture == "ren2014":
                (grad_alpha,) = c.op(self.km.alpha_gradient, [
                    x, alpha, nbr, count, rho_hat, V0, h, sigma,
                ], [c.new("grad_alpha")])
                _, tau = c.op(self.km.ren_drift, [
                    alpha, grad_alpha, accel, rho0, p.densities, p.gravity, p.Cm, p.Dm,
                ], [c.new("drift"), c.new("tau")])
            (v_star,) = c.op(self.kf.nonpressure, [
                x, v_div, accel, nbr, count, xb, vb, bnbr, bcount, t["vol_b"], rho_hat,
                rho0, gamma, tau, p.gravity, nu, V0, h, sigma, dt, self.use_mixture,
            ], [c.new("v_star")])
            # 5. pressure
            if solver == "dfsph":
                v_new, it_den, err_den, kappa_out = self._pressure_solve(
                    c, v_star, "v_star", False, g, state.kappa if sc.warm_start else None)
            elif solver == "iisph":
                v_new, it_den, err_den = self._iisph_solve(c, v_star, g)
            else:
                v_new, it_den, err_den = self._wcsph_pressure(c, v_star, g)
            # 6. advect
            x_new, accel_new = c.op(self.kf.advect, [x, v, v_new, dt],
                                    [c.new("x_new"), c.new("accel_new")])
            # 7. phase step
            if dfmm:
                alpha_new, _ = c.op(self.km.phase_exchange, [
                    x, alpha, accel_new, nbr, count, rho_hat, rho0, p.densities, p.gravity,
                    p.Cm, p.Dm, V0, h, sigma, dt,
                ], [c.new("alpha_new"), t["guard"]])
            elif self.mixture == "ren2014":
                (drift,) = c.op(self.km.ren_drift, [
                    alpha, grad_alpha, accel_new, rho0, p.densities, p.gravity, p.Cm, p.Dm,
                ], [c.new("drift"), c.new("tau")])[:1]
                (alpha_new,) = c.op(self.km.ren_exchange, [
                    x, alpha, drift, nbr, count, rho_hat, V0, h, sigma, dt,
                ], [c.new("alpha_new")])
            else:
                alpha_new = state.alpha.clone()
            if self.mixture != "none" and not grad:
                alpha_new = alpha_new.clone()
            if N < self.N:  # unused rows pass through
                x_new = self._pass_rows(c, x_new, x)
                v_new = self._pass_rows(c, v_new, v)
                accel_new = self._pass_rows(c, accel_new, accel)
                alpha_new = self._pass_rows(c, alpha_new, state.alpha)
            if kappa_out is not None and not grad:  # rows >= N (emitted ones too) are 0
                kappa_out = kappa_out.clone()
            n_out = N
            if sc.emitters:
                n_out = self._emit(state, x_new, v_new, accel_new, alpha_new)
            out = State(
                x=self._export(c, x_new),
                v=self._export(c, v_new),
                alpha=alpha_new,
                accel=self._export(c, accel_new),
                t=state.t + dt,
                scene=sc,
                info={
                    "density_iterations": it_den,
                    "divergence_iterations": it_div,
                    "density_error": err_den,
                    "divergence_error": err_div,
                },
                active_count=n_out,
                kappa=kappa_out,
                _trusted=True,
            )
        return out

    def _emit(self, state: State, x_new: torch.Tensor, v_new: torch.Tensor,
              accel_new: torch.Tensor, alpha_new: torch.Tensor) -> int:
        """Append the particles the emitters release during this step (host-scheduled)."""
        # emitter scenes read the time once per step
        return emit_rows(self.scene, float(state.t), 0, self.n, x_new, v_new, accel_new,
                         alpha_new)

    def guard_count(self) -> int:
        """Pairs whose separation flux was switched off in the last step (diagnostic)."""
        return int(self._t["guard"].item())


def emit_rows(scene: Scene, t0: float, start: int, n: int, x_new: torch.Tensor,
              v_new: torch.Tensor, accel_new: torch.Tensor, alpha_new: torch.Tensor,
              where: str = "") -> int:
    """Write the particles ``scene``'s emitters release in [t0, t0 + dt) s into the rows
    after its ``n`` active ones (``start`` + n onwards of the step's outputs: x, v [m, m/s]
    in the first D columns, accel 0, alpha the emitted fractions, 0 beyond the scene's K
    phases); returns the new active count. SimulationError (prefixed by ``where``) if
    the scene's capacity is exceeded."""
    D, K = scene.dim, scene.phase_count
    dtype, device = x_new.dtype, x_new.device
    for em in scene.emitters:
        x, v = em.emit(t0, t0 + scene.dt, scene.spacing)
        m = len(x)
        if not m:
            continue
        if n + m > scene.capacity:
            raise SimulationError(
                f"{where}emitters need {n + m} particles but the scene's capacity is "
                f"{scene.capacity}; build the Scene with a larger capacity="
            )
        r = slice(start + n, start + n + m)
        x_new[r, :D] = torch.as_tensor(x, dtype=dtype, device=device)
        v_new[r, :D] = torch.as_tensor(v, dtype=dtype, device=device)
        accel_new[r] = 0.0
        alpha_new[r] = 0.0
        alpha_new[r, :K] = torch.as_tensor(em.alpha, dtype=dtype, device=device)
        n += m
    return n


def _solver_for(scene: Scene, device: torch.device, dtype: torch.dtype) -> Solver:
    key = ("solver", str(device), dtype)
    solver = scene._cache.get(key)
    if solver is None:
        solver = Solver(scene, device, dtype)
        scene._cache[key] = solver
    return solver


def step(state: State) -> State:
    """Advance ``state`` by one time step ``state.scene.dt``; returns a new State.

    The input is not modified. Works on CPU and CUDA tensors (float32, or float64).
    States not produced by ``step`` are validated first (:meth:`State.validate`).
    Differentiable with respect to ``x``, ``v``, ``alpha`` and ``accel`` when they
    require grad (for parameter gradients use :class:`Simulator`).
    Raises :class:`SimulationError` when the simulation blows up.
    """
    require_state(state, "torchmix.step")
    if not state.is_trusted():
        state.validate()
    return _solver_for(state.scene, state.device, state.dtype).step(state)


def _checkpointed_step(solver: Solver, state: State, params: Params,
                       pressure_gradient: str) -> State:
    """One step under ``torch.utils.checkpoint``: only its inputs are kept for backward,
    which re-runs it with the same pressure iteration counts."""
    iterations: dict = {}
    box: dict = {}

    def run(x, v, alpha, accel, kappa, *ptensors):
        s = State(x=x, v=v, alpha=alpha, accel=accel, t=state.t, scene=state.scene,
                  active_count=state.active_count, kappa=kappa, _trusted=True)
        out = solver.step(s, Params(*ptensors), pressure_gradient=pressure_gradient,
                          _iterations=iterations)
        box.setdefault("out", out)
        return out.x, out.v, out.alpha, out.accel, out.kappa

    x, v, alpha, accel, kappa = torch.utils.checkpoint.checkpoint(
        run, state.x, state.v, state.alpha, state.accel, state.kappa, *params.tensors(),
        use_reentrant=False,
    )
    out = box["out"]
    return State(x=x, v=v, alpha=alpha, accel=accel, t=out.t, scene=out.scene, info=out.info,
                 active_count=out.active_count, kappa=kappa, _trusted=True)


def rollout(state: State, steps: int, every: int = 1, *, checkpoint: bool = False,
            params: Params | None = None, pressure_gradient: str = "unrolled",
            ) -> tuple[State, list[State]]:
    """Run ``steps`` steps; returns the final state and the states at every ``every``-th.

    Gradients flow through the whole rollout. ``checkpoint=True`` keeps only each
    step's input state for backward and recomputes the step during backward (memory
    grows by one state per step instead of all the step's intermediates).
    """
    require_state(state, "torchmix.rollout")
    if not state.is_trusted():
        state.validate()
    solver = _solver_for(state.scene, state.device, state.dtype)
    if params is None:
        params = solver._params0
    frames = []
    for i in range(steps):
        recording = torch.is_grad_enabled() and any(
            t is not None and t.requires_grad
            for t in (state.x, state.v, state.alpha, state.accel, state.kappa,
                      *params.tensors()))
        if checkpoint and recording:
            state = _checkpointed_step(solver, state, params, pressure_gradient)
        else:
            state = solver.step(state, params, pressure_gradient=pressure_gradient)
        if (i + 1) % every == 0:
            frames.append(state)
    return state, frames


class Simulator(torch.nn.Module):
    """A scene's solver as an ``nn.Module`` whose physical parameters are tensors.

    Parameters (``nn.Parameter``, float64): ``densities`` [K] kg/m^3, ``Cm`` [s],
    ``Dm`` [m^2/s], ``viscosity`` (dimensionless) and ``gravity`` [D] m/s^2. Changing
    them (e.g. ``sim.Cm.data.fill_(0.01)``) changes the physics of the next call, and
    a loss on the returned state backpropagates to them (and to the input state).

    ``sim(state, steps=1, checkpoint=False, pressure_gradient="unrolled")`` returns the
    state after ``steps`` steps; see :func:`rollout` and :meth:`Solver.step` for the
    memory options. Gradients are recorded only in grad mode when something requires
    grad: wrap evaluation in ``torch.no_grad()`` for full forward speed.
    """

    def __init__(self, scene: Scene) -> None:
        super().__init__()
        self.scene = scene
        f = torch.float64
        self.densities = torch.nn.Parameter(torch.tensor(scene.densities, dtype=f))
        self.Cm = torch.nn.Parameter(torch.tensor(scene.Cm, dtype=f))
        self.Dm = torch.nn.Parameter(torch.tensor(scene.Dm, dtype=f))
        self.viscosity = torch.nn.Parameter(torch.tensor(scene.viscosity, dtype=f))
        self.gravity = torch.nn.Parameter(torch.tensor(scene.gravity, dtype=f))

    def params(self, state: State) -> Params:
        """The parameters on the state's device and dtype (differentiable)."""
        return Params.make(self.densities, self.Cm, self.Dm, self.viscosity, self.gravity,
                           state.device, state.dtype)

    def initial_state(self, device: Any = "cpu", dtype: Any = None) -> State:
        return self.scene.initial_state(device=device, dtype=dtype)

    def forward(self, state: State, steps: int = 1, *, checkpoint: bool = False,
                pressure_gradient: str = "unrolled") -> State:
        require_state(state, "Simulator")
        if state.scene is not self.scene:
            raise ValueError("state.scene is not this Simulator's scene")
        if not state.is_trusted():
            state.validate()
        out, _ = rollout(state, steps, every=max(steps, 1), checkpoint=checkpoint,
                         params=self.params(state), pressure_gradient=pressure_gradient)
        return out
