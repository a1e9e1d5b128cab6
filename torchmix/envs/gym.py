"""Gymnasium environments of the pouring task (:mod:`torchmix.envs.pour`).

``gymnasium.make("torchmix/Pour2D-v0")`` (registered on importing :mod:`torchmix.envs`
when ``gymnasium`` is installed: ``pip install 'torchmix[envs]'``) gives a
:class:`PourEnv`: ``reset(seed=s)`` draws the task ``draw_spec(default_rng(s), ...)`` (a
``pour2d`` trajectory's ``params["task_seed"]`` gives its task), ``step(action)`` applies
the (clipped) command for one control frame (``write_every`` solver steps).

Observations follow lerobot's gym conventions (``lerobot.envs.utils.
preprocess_observation``), equal to the exported dataset's features for the same
actions (:mod:`torchmix.export.lerobot`):

* ``pixels``: ``{camera: uint8 [H, W, 3]}`` -> ``observation.images.<camera>``, rendered
  like the export (fluid by phase, cup dark, walls grey) over ``bounds``;
* ``agent_pos``: float32 [2 D + 2], the lip's pose and the last applied command ->
  ``observation.state``;
* ``environment_state``: float32 ``[fill (9), goal (4), grid (G * K)]`` ->
  ``observation.environment_state``.

``reward`` is the task's reward of the new frame; ``terminated`` when the task succeeds
with the cup back upright (|angle| < 0.05 rad), ``truncated`` after ``max_steps``;
``info["is_success"]`` (what lerobot's eval reads) is the frame's success.

:class:`PourVectorEnv` steps many such environments together through
:mod:`torchmix.batch` (one set of kernel launches per solver step for all of them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from .. import batch as tb
from ..export import lerobot as tlr
from ..solver import step as tm_step
from . import pour as tp

UPRIGHT = 0.05
"""rad: the cup counts as back upright below this tilt."""


def default_bounds(sim: Mapping[str, Any], params: Mapping[str, Any]) -> np.ndarray:
    """[D, 2] world bounds [m] that hold every drawable box with its walls (the cameras'
    and the grid's extent)."""
    D = int(sim["dim"])
    s = float(sim["spacing"])
    box = dict(tp.DEFAULTS, **params)["box"]
    if D == 2 and len(box) == 3:
        box = [box[0], box[2]]
    hi = np.array([(r if isinstance(r, (int, float)) else r[1]) for r in box], np.float64)
    hi = np.round(hi / s) * s
    w = tp.WALL * s
    return np.stack([np.full(D, -w), hi + w], 1)


class _Observer:
    """Observations of a task's frame (shared by the single and the vector env)."""

    def __init__(self, dim, bounds, resolution, grid, cameras) -> None:
        self.dim = dim
        self.bounds = np.asarray(bounds, np.float64)
        self.resolution = tuple(int(v) for v in resolution)
        self.cams = tlr.cameras_for(dim, self.bounds, cameras, self.resolution)
        self.grid = tlr.Grid(self.bounds, grid or tlr.DEFAULT_GRID[dim], tp.KMAX)

    def spaces(self) -> spaces.Dict:
        w, h = self.resolution
        D = self.dim
        n_env = 9 + 4 + self.grid.size
        return spaces.Dict({
            "pixels": spaces.Dict({c: spaces.Box(0, 255, (h, w, 3), np.uint8)
                                   for c in self.cams}),
            "agent_pos": spaces.Box(-np.inf, np.inf, (2 * D + 2,), np.float32),
            "environment_state": spaces.Box(-np.inf, np.inf, (n_env,), np.float32),
        })

    def observe(self, task: tp.PourTask, x: np.ndarray, alpha: np.ndarray, t: float,
                prev: np.ndarray, render: bool = True) -> tuple[dict, np.ndarray]:
        """(observation, measures [9]) of fluid ``x`` [N, D], ``alpha`` [N, K] (float32,
        as stored) at time ``t``; ``prev`` is the last applied command."""
        m = task.measures(x, alpha, t).astype(np.float32)
        env = tlr.pour_environment_state(m, task.goal, task.spec.target_phase,
                                         self.grid.summarise(x, alpha, task.V0))
        obs = {"agent_pos": np.concatenate([task.pose(t), prev]).astype(np.float32),
               "environment_state": env}
        if render:
            obs["pixels"] = self.images(task, x, alpha, t)
        return obs, m.astype(np.float64)

    def images(self, task: tp.PourTask, x, alpha, t: float) -> dict[str, np.ndarray]:
        body = task.scene.bodies[0]
        bx, _ = body.evaluate(torch.tensor(t, dtype=torch.float64), torch.float64)
        bx = bx[:, : self.dim].numpy()[task.body_store].astype(np.float32)
        wall = task.wall_x.astype(np.float32)
        pts = np.concatenate([x, wall, bx])
        a = np.zeros((len(pts), alpha.shape[1]), np.float32)
        a[: len(x)] = alpha
        pt = np.concatenate([np.zeros(len(x), int), np.ones(len(wall), int),
                             np.full(len(bx), 2)])
        r = 0.5 * task.s
        return {c: tlr.render_frame(cam, pts, a, pt, len(x), tp.KMAX, r)
                for c, cam in self.cams.items()}


class PourEnv(gym.Env):
    """One pouring task as a Gymnasium environment (see the module docstring).

    Args:
        sim: simulation settings (``dim``, ``spacing``, ``dt``, ``write_every``,
            ``frames``) over :attr:`SIM`, :data:`torchmix.envs.pour.SIM_DEFAULTS`
            (``pour2d``; :class:`Pour3DEnv`: the 3D ones).
        params: the task's parameter ranges over :data:`torchmix.envs.pour.DEFAULTS`.
        resolution: (width, height) of the images [px].
        bounds: [D, 2] extent of the cameras and the grid [m] (default
            :func:`default_bounds`; pass a dataset's ``metadata.json`` bounds to match
            its export).
        grid: cells per axis of the environment-state grid (default 4 per axis).
        max_steps: steps before truncation (default ``frames - 1``, an episode's length).
        device: torch device of the simulation.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}
    SIM: Mapping[str, Any] = tp.SIM_DEFAULTS
    """Default simulation settings (``sim`` overrides them key by key)."""

    def __init__(self, sim: Mapping[str, Any] | None = None,
                 params: Mapping[str, Any] | None = None, *,
                 resolution: tuple[int, int] = (64, 48), bounds=None,
                 grid: Sequence[int] | None = None, cameras: Sequence[str] | None = None,
                 max_steps: int | None = None, render_mode: str | None = "rgb_array",
                 device: str = "cpu") -> None:
        self.sim = dict(self.SIM, **(sim or {}))
        self.params = dict(params or {})
        self.params.pop("weight", None)
        D = int(self.sim["dim"])
        self.dim = D
        b = default_bounds(self.sim, self.params) if bounds is None else bounds
        self.obs_maker = _Observer(D, b, resolution, grid, cameras)
        self.observation_space = self.obs_maker.spaces()
        self.action_space = spaces.Box(-np.inf, np.inf, (D + 1,), np.float32)
        self.max_steps = int(max_steps or int(self.sim["frames"]) - 1)
        self.metadata = dict(self.metadata, render_fps=round(
            1.0 / (float(self.sim["dt"]) * int(self.sim["write_every"]))))
        self.render_mode = render_mode
        self.device = device
        self.task: tp.PourTask | None = None
        self.task_description = ""

    def _spec(self, seed: int | None) -> tp.PourSpec:
        s = int(self.np_random.integers(0, 2**62)) if seed is None else int(seed)
        return tp.draw_spec(np.random.default_rng(s), self.sim, self.params)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.task = tp.PourTask(self._spec(seed), self.sim)
        self.task_description = self.task.task_text()
        self.state = self.task.scene.initial_state(device=self.device)
        self.prev = np.zeros(self.dim + 1)
        self.steps = 0
        obs, self.m = self._observe()
        return obs, self._info()

    def _observe(self):
        st = self.state
        return self.obs_maker.observe(self.task, st.x.detach().cpu().numpy(),
                                      st.alpha.detach().cpu().numpy(), float(st.t),
                                      self.prev, self.render_mode is not None)

    def _info(self) -> dict:
        return {"is_success": self.task.success(self.m), "fill": self.m,
                "task": self.task_description}

    def step(self, action):
        if self.task is None:
            raise RuntimeError("PourEnv.step before reset(): call env.reset(seed=...) first")
        self.prev = self.task.apply(np.asarray(action, np.float64), float(self.state.t))
        for _ in range(int(self.sim["write_every"])):
            self.state = tm_step(self.state)
        self.steps += 1
        obs, self.m = self._observe()
        success = self.task.success(self.m)
        terminated = success and abs(float(self.task.pose(float(self.state.t))[-1])) < UPRIGHT
        truncated = self.steps >= self.max_steps
        return obs, self.task.reward(self.m), terminated, truncated, self._info()

    def render(self):
        st = self.state
        imgs = self.obs_maker.images(self.task, st.x.cpu().numpy(), st.alpha.cpu().numpy(),
                                     float(st.t))
        return next(iter(imgs.values()))


class Pour3DEnv(PourEnv):
    """:class:`PourEnv` in 3D (``torchmix/Pour3D-v0``): defaults
    :data:`torchmix.envs.pour.SIM_DEFAULTS_3D` (the ``pour3d`` recipe); cameras ``front``
    (xz), ``side`` (yz), ``top`` (xy); action ``[v_x, v_y, v_z, omega]`` (omega about +y,
    > 0 pours towards the target); ``agent_pos`` [8]."""

    SIM = tp.SIM_DEFAULTS_3D


class PourVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` pouring tasks stepped together by :func:`torchmix.batch.step`.

    Observations are those of :class:`PourEnv`, stacked along a first axis (``pixels``
    a dict of [n, H, W, 3]). An environment that terminates or truncates is reset at
    once with a fresh task (same-step autoreset: the step returns the new task's first
    observation, the last one is in ``info["final_obs"]``); resetting rebuilds the
    batch. ``render=False`` skips the images (for throughput measurements).
    """

    def __init__(self, num_envs: int, sim: Mapping[str, Any] | None = None,
                 params: Mapping[str, Any] | None = None, *, render: bool = True,
                 device: str = "cpu", **kw) -> None:
        self.envs = [PourEnv(sim, params, device=device,
                             render_mode="rgb_array" if render else None, **kw)
                     for _ in range(num_envs)]
        e = self.envs[0]
        self.num_envs = num_envs
        self.render_images = render
        self.device = device
        self.single_observation_space = e.observation_space
        self.single_action_space = e.action_space
        self.observation_space = gym.vector.utils.batch_space(e.observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(e.action_space, num_envs)
        self.metadata = dict(e.metadata, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        self._rng = np.random.default_rng()

    def _rebatch(self) -> None:
        bs = tb.BatchedScene.from_scenes([e.task.scene for e in self.envs])
        self.bstate = bs.stack([e.state for e in self.envs])

    def reset(self, *, seed: int | Sequence[int] | None = None, options=None):
        seeds = (list(seed) if isinstance(seed, Sequence) else
                 [None if seed is None else int(seed) + i for i in range(self.num_envs)])
        outs = [e.reset(seed=s) for e, s in zip(self.envs, seeds, strict=True)]
        self._rebatch()
        return self._stack([o for o, _ in outs]), self._infos([i for _, i in outs])

    def _stack(self, obs: list[dict]) -> dict:
        out = {k: np.stack([o[k] for o in obs]) for k in ("agent_pos", "environment_state")}
        if self.render_images:
            out["pixels"] = {c: np.stack([o["pixels"][c] for o in obs])
                             for c in obs[0]["pixels"]}
        return out

    @staticmethod
    def _infos(infos: list[dict]) -> dict:
        return {"is_success": np.array([i["is_success"] for i in infos]),
                "fill": np.stack([i["fill"] for i in infos])}

    def step(self, actions):
        actions = np.asarray(actions, np.float64).reshape(self.num_envs, -1)
        times = self.bstate.t.detach().cpu().numpy().reshape(-1)
        for b, e in enumerate(self.envs):
            e.prev = e.task.apply(actions[b], float(times[b]))
        for _ in range(int(self.envs[0].sim["write_every"])):
            self.bstate = tb.step(self.bstate)
        states = self.bstate.to("cpu").split()
        obs, rew, term, trunc, infos = [], [], [], [], []
        final: dict[int, dict] = {}
        reset_any = False
        for b, e in enumerate(self.envs):
            e.state = states[b]
            e.steps += 1
            o, e.m = e._observe()
            success = e.task.success(e.m)
            te = success and abs(float(e.task.pose(float(e.state.t))[-1])) < UPRIGHT
            tr = e.steps >= e.max_steps
            rew.append(e.task.reward(e.m))
            term.append(te)
            trunc.append(tr)
            infos.append(e._info())
            if te or tr:
                final[b] = o
                o, _ = e.reset(seed=int(self._rng.integers(0, 2**62)))
                reset_any = True
            obs.append(o)
        if reset_any:
            self._rebatch()
        info = self._infos(infos)
        if final:
            info["final_obs"] = final
        return (self._stack(obs), np.array(rew), np.array(term), np.array(trunc), info)
