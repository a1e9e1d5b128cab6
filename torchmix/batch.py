"""Many scenes advanced by one set of kernel launches (forward only, DFSPH + dfmm).

On a GPU a small scene (a few thousand particles) is launch bound: a step costs the
same ~2 ms whatever N. :class:`BatchedScene` stacks the particles of B scenes into one
set of arrays (scene b owns rows ``[starts[b], starts[b] + counts[b])``) and
:func:`step` advances all of them with the launches of one step.

Isolation: the neighbour search uses a *grouped* Warp hash grid (group = scene id), so a
query visits only its own scene's points. Scenes therefore keep their own coordinates
(no translation, so float32 positions round exactly as alone), and each scene gets the
neighbour lists it gets alone, in the same order. Per-scene parameters (phase
densities, Cm, Dm, viscosity h c_s, gravity, domain, mixture on/off) are tables indexed
by a per-particle scene id (kernels in :mod:`torchmix.kernels.batch`). Phases are
padded to Kmax: a scene with fewer phases has alpha = 0 in the padded columns, which
add exact zeros everywhere (and stay 0).

Pressure solves converge per scene: each Jacobi iteration computes every scene's mean
error (float64 sums over the scene id), a scene that meets its own stopping rule
(``it >= min_iterations and err <= tol`` or ``it >= max_iterations``) is frozen (its
velocities no longer change), and the batch iterates until all are frozen. Each scene
thus runs exactly the iterations it runs alone, up to the rounding of the error sum
(float64 here, the dtype of the state alone). The rule runs on the device
(``kernels.batch.converge``), so a whole solve is a device-side loop: captured once as a
Warp graph (``wp.capture_while``) and replayed every step where graphs are on
(``USE_GRAPHS``: on by default, CPU and CUDA; ``TORCHMIX_GRAPHS=0`` turns it off), else
run with one host read of the loop flag per iteration.

Requirements on the scenes of one batch: same dim, spacing, support_factor, dt,
solver ``"dfsph"``, warm_start, the mixture ``"dfmm"`` (or one phase). Emitter scenes
keep their capacity of rows; the rows not yet filled are not live (no neighbours, never
a neighbour: the grid holds them in group B) and pass through each step, and the
emitters append to each scene's rows at the host-scheduled times they would alone.
Everything else (container, walls, moving bodies, fluid, K, densities, Cm, Dm,
viscosity, speed_scale / sound_speed, gravity, tolerances, iteration bounds,
neighbour capacities) may differ. Gradients are not supported.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import warp as wp

from . import ops
from .kernels import batch as k_batch
from .kernels import dfsph as k_dfsph
from .kernels import forces as k_forces
from .kernels import neighbors as k_nbr
from .scene import Scene, check_memory, cubic_spline_sigma
from .solver import WARM_START_SCALE, SimulationError, emit_rows
from .state import State, require_state

__all__ = ["BatchedScene", "BatchedState", "BatchError", "step", "rollout"]


# The pressure solves as captured Warp graphs: a device-side loop (wp.capture_while) with
# no host round trip per iteration; same floats as the eager solve (it replays the same
# launches). TORCHMIX_GRAPHS unset, "auto" or "1": on (CPU and CUDA; on an H100 the mix2d
# draws step 3.1x faster at B = 64, docs/benchmarks.md); "0": never (eager, one host read
# of the loop flag per Jacobi iteration).
USE_GRAPHS: bool = os.environ.get("TORCHMIX_GRAPHS", "auto") != "0"


class BatchError(ValueError):
    """The scenes (or states) cannot be batched; the message says why."""


# A SimulationError raised by the batched step has ``scenes``: the indices (into the
# batch) of the scenes that failed; the other scenes' states are still good.


def _vec3(values) -> tuple[float, float, float]:
    v = tuple(float(c) for c in values) + (0.0,) * (3 - len(values))
    return v[:3]


@dataclass(frozen=True, eq=False)
class BatchedScene:
    """B scenes stacked for one solver (build with :meth:`from_scenes`)."""

    scenes: tuple[Scene, ...]
    starts: tuple[int, ...]
    counts: tuple[int, ...]
    bstarts: tuple[int, ...]
    bcounts: tuple[int, ...]
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @staticmethod
    def from_scenes(scenes: Sequence[Scene]) -> BatchedScene:
        scenes = tuple(scenes)
        if not scenes:
            raise BatchError("need at least one scene")
        s0 = scenes[0]
        for b, sc in enumerate(scenes):
            if not isinstance(sc, Scene):
                raise BatchError(f"scenes[{b}] is not a torchmix.Scene")
            for name in ("dim", "spacing", "support_factor", "dt", "warm_start"):
                if getattr(sc, name) != getattr(s0, name):
                    raise BatchError(
                        f"scenes[{b}] ({sc.name}) has {name}={getattr(sc, name)!r} but "
                        f"scenes[0] has {getattr(s0, name)!r}; a batch shares {name}")
            if sc.solver != "dfsph":
                raise BatchError(f"scenes[{b}] ({sc.name}): only solver='dfsph' is batched, "
                                 f"got {sc.solver!r}")
            if sc.phase_count > 1 and sc.mixture != "dfmm":
                raise BatchError(f"scenes[{b}] ({sc.name}): only mixture='dfmm' is batched, "
                                 f"got {sc.mixture!r}")
        counts = tuple(sc.capacity for sc in scenes)
        starts = tuple(int(c) for c in np.concatenate([[0], np.cumsum(counts)[:-1]]))
        bcounts = tuple(sc.boundary_count for sc in scenes)
        bstarts = tuple(int(c) for c in np.concatenate([[0], np.cumsum(bcounts)[:-1]]))
        return BatchedScene(scenes, starts, counts, bstarts, bcounts)

    @property
    def size(self) -> int:
        return len(self.scenes)

    @property
    def dim(self) -> int:
        return self.scenes[0].dim

    @property
    def capacity(self) -> int:
        return int(sum(self.counts))

    @property
    def boundary_count(self) -> int:
        return int(sum(self.bcounts))

    @property
    def phase_count(self) -> int:
        """Kmax, the largest phase count (the columns of the batch's alpha)."""
        return max(sc.phase_count for sc in self.scenes)

    def rows(self, b: int) -> slice:
        return slice(self.starts[b], self.starts[b] + self.counts[b])

    def initial_state(self, device: Any = "cpu", dtype: Any = None) -> BatchedState:
        return self.stack([sc.initial_state(device=device, dtype=dtype) for sc in self.scenes])

    def stack(self, states: Sequence[State]) -> BatchedState:
        """The batch's state from one State per scene (in the order of ``scenes``)."""
        states = list(states)
        if len(states) != self.size:
            raise BatchError(f"need {self.size} states, got {len(states)}")
        ref = states[0]
        K = self.phase_count
        xs, vs, als, acs, ks, ts = [], [], [], [], [], []
        for b, (sc, st) in enumerate(zip(self.scenes, states, strict=True)):
            require_state(st, f"BatchedScene.stack: states[{b}]")
            if st.scene is not sc:
                raise BatchError(f"states[{b}].scene is not scenes[{b}]")
            if not st.is_trusted():
                st.validate()
            if st.dtype != ref.dtype or st.device != ref.device:
                raise BatchError(f"states[{b}] is {st.dtype} on {st.device}, states[0] "
                                 f"{ref.dtype} on {ref.device}")
            if st.x.requires_grad or st.v.requires_grad or st.alpha.requires_grad:
                raise BatchError("the batched solver has no gradients; detach the states")
            xs.append(st.x)
            vs.append(st.v)
            als.append(torch.nn.functional.pad(st.alpha, (0, K - sc.phase_count)))
            acs.append(st.accel)
            ts.append(st.t.reshape(1).to(torch.float64))
            if sc.warm_start:
                ks.append(torch.zeros(sc.capacity, dtype=ref.dtype, device=ref.device)
                          if st.kappa is None else st.kappa)
        kappa = torch.cat(ks) if ks and any(st.kappa is not None for st in states) else None
        return BatchedState(x=torch.cat(xs), v=torch.cat(vs), alpha=torch.cat(als),
                            accel=torch.cat(acs), t=torch.cat(ts), batch=self, kappa=kappa,
                            info=[dict(st.info) for st in states],
                            active=tuple(int(st.active_count) for st in states))


@dataclass(frozen=True, eq=False)
class BatchedState:
    """The stacked state of a :class:`BatchedScene`: x, v, accel [N, D], alpha
    [N, Kmax], t [B] (float64), kappa [N] or None, info: one dict per scene, active:
    each scene's active rows (the first ``active[b]`` of its ``capacity``; emitters
    fill the rest; None: all rows)."""

    x: torch.Tensor
    v: torch.Tensor
    alpha: torch.Tensor
    accel: torch.Tensor
    t: torch.Tensor
    batch: BatchedScene
    kappa: torch.Tensor | None = None
    info: list = field(default_factory=list)
    active: tuple[int, ...] | None = None

    @property
    def active_counts(self) -> tuple[int, ...]:
        return self.batch.counts if self.active is None else self.active

    @property
    def device(self) -> torch.device:
        return self.x.device

    @property
    def dtype(self) -> torch.dtype:
        return self.x.dtype

    def scene_state(self, b: int) -> State:
        """Scene b's own State (rows and phases of that scene; tensors are views)."""
        sc, r = self.batch.scenes[b], self.batch.rows(b)
        kappa = self.kappa[r] if self.kappa is not None else None
        return State(x=self.x[r], v=self.v[r], alpha=self.alpha[r, : sc.phase_count],
                     accel=self.accel[r], t=self.t[b].clone(), scene=sc,
                     info=dict(self.info[b]) if self.info else {},
                     active_count=self.active_counts[b], kappa=kappa, _trusted=True)

    def to(self, device: Any) -> BatchedState:
        """The same batched state on another device (one copy per tensor, e.g. to read
        all scenes' frames with a handful of transfers instead of a few per scene)."""
        def cv(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device=device)

        return BatchedState(x=cv(self.x), v=cv(self.v), alpha=cv(self.alpha),
                            accel=cv(self.accel), t=cv(self.t), batch=self.batch,
                            kappa=cv(self.kappa), info=self.info, active=self.active)

    def split(self) -> list[State]:
        """One State per scene, in the order of the batch's scenes."""
        return [self.scene_state(b) for b in range(self.batch.size)]


class BatchedSolver:
    """Preallocated buffers and per-scene tables of one BatchedScene on one device."""

    def __init__(self, batch: BatchedScene, device: torch.device, dtype: torch.dtype) -> None:
        check_memory(batch.scenes, device, dtype)
        self.batch, self.device, self.dtype = batch, device, dtype
        self.wp_device = wp.device_from_torch(device)
        f64 = dtype == torch.float64
        self.s = wp.float64 if f64 else wp.float32
        pick = (lambda m: m.F64) if f64 else (lambda m: m.F32)
        self.kn, self.kb, self.kp, self.kf = pick(k_nbr), pick(k_batch), pick(k_dfsph), \
            pick(k_forces)
        self.V = wp.types.vector(3, self.s)
        scenes = batch.scenes
        s0 = scenes[0]
        B, N, K, D, Nb = batch.size, batch.capacity, batch.phase_count, batch.dim, \
            batch.boundary_count
        self.B, self.N, self.K, self.D, self.Nb = B, N, K, D, Nb
        self.h = s0.h
        self.sigma = cubic_spline_sigma(D, self.h)
        self.V0 = s0.rest_volume
        self.dt = s0.dt
        self.warm = s0.warm_start

        def buf(*shape, dt=dtype):
            return torch.zeros(shape, dtype=dt, device=device)

        def tab(values, dt=dtype):
            return torch.as_tensor(np.asarray(values), dtype=dt, device=device).contiguous()

        t = self._t = {}
        for name in ("x", "v", "accel", "v_div", "v_star", "x_new", "accel_new", "wall"):
            t[name] = buf(N, 3)
        t["alpha"] = buf(N, K)
        t["alpha_new"] = buf(N, K)
        for name in ("rho0", "gamma", "rho_hat", "factor", "kappa", "err", "kappa_sum"):
            t[name] = buf(N)
        t["tau"] = buf(N, 3, 3)
        mn = max(sc.max_neighbors for sc in scenes)
        mbn = max(sc.max_boundary_neighbors for sc in scenes)
        t["nbr"] = buf(N, mn, dt=torch.int32)
        t["count"] = buf(N, dt=torch.int32)
        t["bnbr"] = buf(N, mbn, dt=torch.int32)
        t["bcount"] = buf(N, dt=torch.int32)
        t["health"] = buf(B * k_nbr.HEALTH_SIZE, dt=torch.int32)
        t["guard"] = buf(1, dt=torch.int32)
        t["xf"] = buf(N, 3, dt=torch.float32)
        t["xb"] = buf(Nb, 3)
        t["vb"] = buf(Nb, 3)
        t["xbf"] = buf(Nb, 3, dt=torch.float32)
        sid = np.concatenate([np.full(c, b) for b, c in enumerate(batch.counts)])
        bsid = np.concatenate([np.full(c, b) for b, c in enumerate(batch.bcounts)])
        t["sid"] = tab(sid, torch.int32)
        t["bsid"] = tab(bsid, torch.int32)
        # rows an emitter has not filled yet: live 0, grid group B (never a neighbour)
        self._sid_np = sid.astype(np.int32)
        t["live"] = buf(N, dt=torch.int32)
        t["gid"] = buf(N, dt=torch.int32)
        self._rows: tuple[int, ...] | None = None
        self.emitter_scenes = [b for b, sc in enumerate(scenes) if sc.emitters]
        vols = []
        for b, sc in enumerate(scenes):
            x, v, _ = sc.boundary_state(torch.zeros((), dtype=torch.float64), device, dtype)
            r = slice(batch.bstarts[b], batch.bstarts[b] + batch.bcounts[b])
            t["xb"][r, :D] = x
            t["vb"][r, :D] = v
            vols += [sc.boundary.volume] + [bd.volume for bd in sc.bodies]
        t["vol_b"] = tab(np.concatenate(vols) if vols else np.zeros(0))
        t["xbf"].copy_(t["xb"])
        # per-scene tables
        rho = np.array([list(sc.densities) + [sc.densities[0]] * (K - sc.phase_count)
                        for sc in scenes])
        t["rho_k"] = tab(rho)
        t["Cm"] = tab([sc.Cm for sc in scenes])
        t["Dm"] = tab([sc.Dm for sc in scenes])
        # nu h c_s, rounded as the single-scene solver rounds it (a tensor product)
        t["nu"] = torch.cat([
            torch.as_tensor(sc.viscosity, dtype=dtype).reshape(1) * (sc.h * float(sc.sound_speed))
            for sc in scenes]).to(device).contiguous()
        t["gravity"] = tab([_vec3(sc.gravity) for sc in scenes])
        self.mix_np = np.array([int(sc.phase_count > 1 and sc.mixture == "dfmm")
                                for sc in scenes], np.int32)
        t["mix"] = tab(self.mix_np, torch.int32)
        lo, hi = [], []
        for sc in scenes:
            a, b_ = _vec3(sc.domain[0]), _vec3(sc.domain[1])
            if D == 2:
                a, b_ = (a[0], a[1], -self.h), (b_[0], b_[1], self.h)
            lo.append(a)
            hi.append(b_)
        t["lo"], t["hi"] = tab(lo), tab(hi)
        # the pressure solves' per-scene stopping rule, run on the device (converge)
        t["active"] = buf(B, dt=torch.int32)
        t["all_active"] = torch.ones(B, dtype=torch.int32, device=device)
        t["it"] = buf(1, dt=torch.int32)
        t["cond"] = buf(1, dt=torch.int32)
        t["err_sum"] = buf(B, dt=torch.float64)
        t["counts"] = buf(B, dt=torch.float64)  # active rows per scene (_set_rows)
        t["tol_div"] = tab([sc.tol_divergence for sc in scenes], torch.float64)
        t["tol_den"] = tab([sc.tol_density for sc in scenes], torch.float64)
        t["min_div"] = tab(np.ones(B), torch.int32)
        t["min_den"] = tab([sc.min_iterations for sc in scenes], torch.int32)
        t["max_it"] = tab([sc.max_iterations for sc in scenes], torch.int32)
        # per solve (0 divergence, 1 density): iterations, final error, 1 if not finite
        t["stats"] = buf(2, 3, B, dt=torch.float64)
        self._graphs: dict[Any, Any] = {}
        self._capture_ok = True
        self._capture_stream = None  # CUDA: captures run on a side stream
        self._body_graph = None  # CUDA: the body motions as a torch CUDA graph
        self._body_capture_ok = True
        self._steps = 0
        self.body_scenes = [b for b, sc in enumerate(scenes) if sc.bodies]

        V = self.V
        vec = ("x", "v", "accel", "v_div", "v_star", "x_new", "accel_new", "xb", "vb",
               "gravity", "lo", "hi")
        w = self._w = {}
        for name, tensor in t.items():
            if name in vec:
                w[name] = ops.cache_view(tensor, V)
            elif name in ("xf", "xbf"):
                w[name] = ops.cache_view(tensor, wp.vec3)
            elif name == "tau":
                w[name] = ops.cache_view(tensor, self.kb.M)
            else:
                w[name] = ops.cache_view(tensor, wp.dtype_from_torch(tensor.dtype))
        dims = (128, 128, 128) if D == 3 else (256, 256, 1)
        self.grid = wp.HashGrid(*dims, device=self.wp_device)
        self.bgrid = None
        if Nb:
            self.bgrid = wp.HashGrid(*dims, device=self.wp_device)
            with self._stream_scope():
                self.bgrid.build(w["xbf"], float(self.h), groups=w["bsid"])

    # -- helpers ------------------------------------------------------------------
    def _op(self, kernel, inputs, outputs) -> tuple:
        return ops.launch(kernel, self.N, inputs, outputs, stream=self._wp_stream(),
                          device=self.wp_device)

    def _stream_scope(self):
        """Warp's stream = PyTorch's current stream (the hash-grid builds run on it)."""
        if self.device.type == "cuda":
            return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.device)))
        return wp.ScopedDevice(self.wp_device)

    def _name(self, b: int) -> str:
        return f"scene {b} ({self.batch.scenes[b].name})"

    def _check_health(self) -> None:
        hv = self._t["health"].cpu().numpy().reshape(self.B, k_nbr.HEALTH_SIZE)
        if not hv.any():
            return
        bad = np.nonzero(hv.any(1))[0]
        msgs = []
        for b in bad:
            row, sc = hv[b], self.batch.scenes[b]
            if row[k_nbr.HEALTH_NONFINITE]:
                msgs.append(f"{self._name(b)}: {row[k_nbr.HEALTH_NONFINITE]} particles have "
                            "non-finite positions (blew up; reduce dt or raise viscosity)")
            if row[k_nbr.HEALTH_OUTSIDE]:
                msgs.append(f"{self._name(b)}: {row[k_nbr.HEALTH_OUTSIDE]} particles left the "
                            f"domain {sc.domain}")
            if row[k_nbr.HEALTH_FLUID_OVERFLOW] or row[k_nbr.HEALTH_BOUNDARY_OVERFLOW]:
                over = row[k_nbr.HEALTH_FLUID_OVERFLOW] + row[k_nbr.HEALTH_BOUNDARY_OVERFLOW]
                msgs.append(f"{self._name(b)}: neighbour lists overflowed for {over} "
                            "particles; raise max_neighbors / max_boundary_neighbors")
        err = SimulationError("; ".join(msgs))
        err.scenes = [int(b) for b in bad]
        raise err

    def _wp_stream(self):
        """The Warp stream launches go to: PyTorch's current one, or the capture stream
        while a graph is being captured (None on the CPU)."""
        if self._capture_stream is not None:
            return self._capture_stream
        return ops.warp_stream(self.device)

    def _graphed(self, key: Any, run) -> None:
        """Run ``run`` (Warp launches on persistent buffers only) as a captured graph,
        replayed on later calls; eagerly on the first step (it loads the kernels), when
        graphs are off (``USE_GRAPHS``), or where this Warp / driver cannot capture (CPU
        captures need a recent Warp, conditional CUDA graph nodes CUDA 12.4)."""
        on = USE_GRAPHS
        graph = self._graphs.get(key) if on else None
        if graph is None and on and self._capture_ok and self._steps > 0:
            graph = self._capture(run)
            if graph is not None:
                self._graphs[key] = graph
        if graph is None:
            run()
        elif self.device.type == "cuda":
            wp.capture_launch(graph, stream=self._wp_stream())
        else:
            wp.capture_launch(graph)

    def _capture(self, run):
        if self.device.type == "cuda":
            # the legacy default stream cannot be captured: capture on a side stream (the
            # graph is then launched on PyTorch's current stream, in its order)
            side = wp.Stream(self.wp_device)
            cap = wp.ScopedCapture(stream=side)
        else:
            side, cap = None, wp.ScopedCapture(device=self.wp_device)
        try:
            with ops.capturing(), cap:
                self._capture_stream = side
                run()
            return cap.graph
        except Exception as exc:  # noqa: BLE001 - any failure: fall back to eager solves
            self._capture_ok = False
            warnings.warn(f"torchmix.batch: cannot capture the pressure solve as a graph on "
                          f"{self.device} ({type(exc).__name__}: {exc}); it runs with one host "
                          "check per iteration instead", RuntimeWarning, stacklevel=3)
            return None
        finally:
            self._capture_stream = None

    def _set_rows(self, active: tuple[int, ...]) -> None:
        """live, gid and the per-scene counts for these active rows (on change only)."""
        if active == self._rows:
            return
        live = np.zeros(self.N, np.int32)
        for b, n in enumerate(active):
            live[self.batch.starts[b]:self.batch.starts[b] + n] = 1
        t = self._t
        t["live"].copy_(torch.from_numpy(live))
        t["gid"].copy_(torch.from_numpy(np.where(live != 0, self._sid_np, self.B)
                                        .astype(np.int32)))
        t["counts"].copy_(torch.tensor(active, dtype=torch.float64))
        self._rows = tuple(active)

    def _emit(self, state: BatchedState, x_new: torch.Tensor, v_new: torch.Tensor,
              accel_new: torch.Tensor, alpha_new: torch.Tensor) -> tuple[int, ...]:
        """Append the particles each emitter scene releases during this step (as
        ``Solver._emit`` does alone); returns the new active rows per scene."""
        active = list(state.active_counts)
        times = state.t.cpu().numpy()  # emitter scenes read the time once per step
        for b in self.emitter_scenes:
            try:
                active[b] = emit_rows(self.batch.scenes[b], float(times[b]),
                                      self.batch.starts[b], active[b], x_new, v_new,
                                      accel_new, alpha_new, where=f"{self._name(b)}: ")
            except SimulationError as err:
                err.scenes = [b]
                raise
        return tuple(active)

    def _place_bodies(self, times: torch.Tensor) -> None:
        """The moving bodies' particles at the scenes' ``times`` [B] into xb, vb."""
        batch, D, xb, vb = self.batch, self.D, self._t["xb"], self._t["vb"]
        for b in self.body_scenes:
            sc = batch.scenes[b]
            r0 = batch.bstarts[b] + sc.boundary.count
            for body in sc.bodies:
                bx, bv = body.evaluate(times[b], self.dtype)
                xb[r0:r0 + body.count, :D] = bx[:, :D]
                vb[r0:r0 + body.count, :D] = bv[:, :D]
                r0 += body.count

    def _bodies(self, times: torch.Tensor) -> None:
        """:meth:`_place_bodies`; on CUDA with graphs on, replayed as one captured CUDA
        graph of its torch ops (a few dozen small kernels per body otherwise launched
        from Python every step; the replay runs the same kernels, so the same floats)."""
        if self.device.type != "cuda" or not USE_GRAPHS or not self._body_capture_ok:
            self._place_bodies(times)
            return
        if self._body_graph is None and self._steps > 0:
            try:
                self._body_graph = self._capture_bodies(times)
            except Exception as exc:  # noqa: BLE001 - fall back to eager placement
                self._body_capture_ok = False
                warnings.warn(f"torchmix.batch: cannot capture the body motions as a CUDA "
                              f"graph ({type(exc).__name__}: {exc}); evaluating them eagerly",
                              RuntimeWarning, stacklevel=3)
        if self._body_graph is None:
            self._place_bodies(times)
            return
        self._t["t_body"].copy_(times)
        self._body_graph.replay()

    def _capture_bodies(self, times: torch.Tensor):
        from . import bodies

        self._t["t_body"] = times.detach().clone()
        cur = torch.cuda.current_stream(self.device)
        side = torch.cuda.Stream(self.device)
        side.wait_stream(cur)
        with torch.cuda.stream(side):  # warm-up: constants cached, libraries initialised
            self._place_bodies(self._t["t_body"])
        cur.wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self._place_bodies(self._t["t_body"])
        # the graph reads the motions' cached constant tensors: keep them alive
        self._body_refs = list(bodies._CONSTS.values())
        return graph

    def _jacobi(self, out: torch.Tensor, divergence: bool, g: dict,
                warm: torch.Tensor | None) -> torch.Tensor | None:
        """The batched DFSPH Jacobi solve on ``out`` (in place), converging per scene (see
        the module doc); iterations and errors land in ``stats[0 if divergence else 1]``.
        Returns the accumulated kappa of a warm-started density solve (else None)."""
        t, kp, kb = self._t, self.kp, self.kb
        dt = self.dt
        press = [g["x"], g["nbr"], g["count"], g["wall"]]  # apply_pressure's geometry
        kap_in = [g["x"], out, g["nbr"], g["count"], g["xb"], g["vb"], g["bnbr"],
                  g["bcount"], g["vol_b"], g["rho_hat"], g["factor"], self.V0, self.h,
                  self.sigma, dt]
        ksum = None
        accumulate = 0
        if self.warm and not divergence:
            ksum = t["kappa_sum"]
            ksum.zero_()
            accumulate = 1
            if warm is not None:
                _, e0 = self._op(kp.kappa, kap_in + [0], [t["kappa"], t["err"]])
                self._op(kp.warm_kappa, [warm, e0, WARM_START_SCALE], [ksum])
                self._op(kb.apply_pressure, press + [
                    g["rho0"], g["gamma"], ksum, self.V0, self.h, self.sigma, dt, t["sid"],
                    t["all_active"], 0, out], [out, ksum])
        tag = "div" if divergence else "den"
        stats = t["stats"][0 if divergence else 1]
        rule = [t["err_sum"], t["counts"], t[f"tol_{tag}"], t[f"min_{tag}"], t["max_it"],
                t["it"], t["active"], stats]

        def kappa_and_check() -> None:
            # converged scenes are skipped (kappa = error = 0 there)
            self._op(kb.kappa, kap_in + [int(divergence), t["sid"], t["live"], t["active"]],
                     [t["kappa"], t["err_sum"]])
            ops.launch(kb.converge, 1, rule, [t["cond"]], stream=self._wp_stream(),
                       device=self.wp_device)

        def iteration() -> None:
            self._op(kb.apply_pressure, press + [
                g["rho0"], g["gamma"], t["kappa"], self.V0, self.h, self.sigma, dt, t["sid"],
                t["active"], accumulate, out], [out, t["kappa_sum"]])
            kappa_and_check()

        def solve() -> None:
            ops.launch(kb.solve_reset, self.B, [], [t["err_sum"], t["it"], t["active"],
                                                    stats],
                       stream=self._wp_stream(), device=self.wp_device)
            kappa_and_check()
            wp.capture_while(self._w["cond"], iteration, stream=self._wp_stream())

        self._graphed((tag, accumulate), solve)
        return ksum

    def _solve_results(self) -> np.ndarray:
        """stats [2, 3, B] on the host (read after the health check);
        raises SimulationError for scenes whose pressure solve went non-finite."""
        st = self._t["stats"].cpu().numpy()
        bad = np.nonzero(st[:, 2].any(0))[0]
        if len(bad):
            err = SimulationError(
                "the pressure solve produced non-finite values in "
                f"{', '.join(self._name(int(b)) for b in bad)}; reduce Scene.dt")
            err.scenes = [int(b) for b in bad]
            raise err
        return st

    # -- the step -----------------------------------------------------------------
    def step(self, state: BatchedState) -> BatchedState:
        if torch.is_grad_enabled() and any(
                u is not None and u.requires_grad
                for u in (state.x, state.v, state.alpha, state.accel, state.kappa)):
            raise BatchError("the batched solver has no gradients: the state requires grad; "
                             "detach it or step the scenes alone with torchmix.step")
        batch, t, w, D = self.batch, self._t, self._w, self.D
        kb, kp, kf, kn = self.kb, self.kp, self.kf, self.kn
        h, sigma, V0, dt = self.h, self.sigma, self.V0, self.dt
        with torch.no_grad(), self._stream_scope():
            self._set_rows(tuple(state.active_counts))
            x, v, accel, alpha = t["x"], t["v"], t["accel"], t["alpha"]
            x[:, :D] = state.x
            v[:, :D] = state.v
            accel[:, :D] = state.accel
            alpha.copy_(state.alpha)
            t["health"].zero_()
            t["guard"].zero_()
            xb, vb = t["xb"], t["vb"]
            if self.body_scenes:
                self._bodies(state.t)
                t["xbf"].copy_(xb)
                self.bgrid.build(w["xbf"], float(h), groups=w["bsid"])
            # 1. neighbours (grouped by scene)
            self._op(kn.to_vec3f, [x], [t["xf"]])
            self.grid.build(w["xf"], float(h), groups=w["gid"])
            nbr, count, bnbr, bcount = t["nbr"], t["count"], t["bnbr"], t["bcount"]
            self._op(kb.neighbor_list, [self.grid.id, x, x, t["sid"], t["live"], h, 1,
                                        k_nbr.HEALTH_FLUID_OVERFLOW],
                     [nbr, count, t["health"]])
            if self.bgrid is not None:
                self._op(kb.neighbor_list, [self.bgrid.id, x, xb, t["sid"], t["live"], h, 0,
                                            k_nbr.HEALTH_BOUNDARY_OVERFLOW],
                         [bnbr, bcount, t["health"]])
            else:
                bcount.zero_()
            geo = [x, nbr, count, xb, bnbr, bcount, t["vol_b"]]
            # 2. mixture properties, density, DFSPH factor
            rho0, gamma = self._op(kb.mixture_props, [alpha, t["rho_k"], t["sid"], t["mix"]],
                                   [t["rho0"], t["gamma"]])
            rho_hat, _ = self._op(kb.density, geo + [V0, h, sigma, t["sid"], t["live"], t["lo"],
                                                     t["hi"]], [t["rho_hat"], t["health"]])
            (wall,) = self._op(kp.wall_term, geo + [rho0, h, sigma], [t["wall"]])
            (factor,) = self._op(kp.factor, geo + [wall, rho0, gamma, V0, h, sigma],
                                 [t["factor"]])
            g = dict(x=x, nbr=nbr, count=count, xb=xb, vb=vb, bnbr=bnbr, bcount=bcount,
                     vol_b=t["vol_b"], rho0=rho0, gamma=gamma, rho_hat=rho_hat, factor=factor,
                     wall=wall)
            # 3. divergence solve
            t["v_div"].copy_(v)
            v_div = t["v_div"]
            self._jacobi(v_div, True, g, None)
            # 4. non-pressure accelerations
            (tau,) = self._op(kb.drift_stress, [alpha, accel, rho0, t["rho_k"], t["sid"],
                                                t["gravity"], t["Cm"], t["mix"]], [t["tau"]])
            (v_star,) = self._op(kb.nonpressure, [
                x, v_div, accel, nbr, count, xb, vb, bnbr, bcount, t["vol_b"], rho_hat, rho0,
                gamma, tau, t["sid"], t["gravity"], t["nu"], t["mix"], V0, h, sigma, dt,
            ], [t["v_star"]])
            # 5. density solve
            warm = state.kappa if self.warm else None
            ksum = self._jacobi(v_star, False, g, warm)
            v_new = v_star
            # 6. advect
            x_new, accel_new = self._op(kf.advect, [x, v, v_new, dt],
                                        [t["x_new"], t["accel_new"]])
            # 7. phase step
            (alpha_new,) = self._op(kb.phase_exchange, [
                x, alpha, accel_new, nbr, count, rho_hat, rho0, t["rho_k"], t["sid"],
                t["gravity"], t["Cm"], t["Dm"], t["mix"], V0, h, sigma, dt,
            ], [t["alpha_new"], t["guard"]])[:1]
            # the step's host syncs, at its end (a scene that failed ran on, bounded by
            # its iteration limits; the health message names the first cause)
            self._check_health()
            st = self._solve_results()
            if self._rows != self.batch.counts:  # rows not yet emitted pass through
                self._op(kb.pass_inactive, [t["live"], x, v, accel, alpha,
                                            int(ksum is not None)],
                         [x_new, v_new, accel_new, alpha_new, t["kappa_sum"]])
            active = state.active
            if self.emitter_scenes:
                active = self._emit(state, x_new, v_new, accel_new, alpha_new)
            self._steps += 1
            info = [{"density_iterations": int(st[1, 0, b]),
                     "divergence_iterations": int(st[0, 0, b]),
                     "density_error": float(st[1, 1, b]),
                     "divergence_error": float(st[0, 1, b])} for b in range(self.B)]
            return BatchedState(
                x=x_new[:, :D].clone(), v=v_new[:, :D].clone(), alpha=alpha_new.clone(),
                accel=accel_new[:, :D].clone(), t=state.t + dt, batch=batch,
                kappa=None if ksum is None else ksum.clone(), info=info, active=active)


def _solver_for(batch: BatchedScene, device: torch.device, dtype: torch.dtype) -> BatchedSolver:
    key = ("solver", str(device), dtype)
    solver = batch._cache.get(key)
    if solver is None:
        solver = batch._cache[key] = BatchedSolver(batch, device, dtype)
    return solver


def step(state: BatchedState) -> BatchedState:
    """Advance every scene of the batch by one time step (forward only)."""
    return _solver_for(state.batch, state.device, state.dtype).step(state)


def rollout(state: BatchedState, steps: int) -> BatchedState:
    """``steps`` batched steps; returns the final BatchedState."""
    solver = _solver_for(state.batch, state.device, state.dtype)
    for _ in range(steps):
        state = solver.step(state)
    return state
