"""Simulated robot tasks on torchmix scenes: the pouring task (:mod:`torchmix.envs.pour`)
and its Gymnasium environments (:mod:`torchmix.envs.gym`, ids ``torchmix/Pour2D-v0``)."""
