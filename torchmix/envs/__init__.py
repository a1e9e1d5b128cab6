"""Simulated robot tasks on torchmix scenes: the pouring task (:mod:`torchmix.envs.pour`)
and its Gymnasium environments (:mod:`torchmix.envs.gym`, ids ``torchmix/Pour2D-v0`` and
``torchmix/Pour3D-v0``)."""

try:  # the Gymnasium ids, when the optional extra is installed (pip install 'torchmix[envs]')
    import gymnasium as _gym
except ImportError:  # pragma: no cover - the extra is absent
    _gym = None

if _gym is not None and "torchmix/Pour2D-v0" not in _gym.registry:
    _gym.register(id="torchmix/Pour2D-v0", entry_point="torchmix.envs.gym:PourEnv")
if _gym is not None and "torchmix/Pour3D-v0" not in _gym.registry:
    _gym.register(id="torchmix/Pour3D-v0", entry_point="torchmix.envs.gym:Pour3DEnv")
