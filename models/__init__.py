"""Learned baselines for torchmix datasets: the GNS, its training, evaluation and the
learned-vs-physical benchmark.

    torchmix train --data data/quickstart --out runs/gns      # --preset tiny on a CPU
    torchmix evaluate --ckpt runs/gns/best.pt --data data/quickstart --out eval/
    torchmix bench-learned --ckpt runs/gns/best.pt --data data/quickstart --out bench/

(or ``python -m models train|evaluate|bench ...``).

Depends on torchmix (file format, neighbour search, solver); never on datagen.
"""

from .case import Case, dalpha_std_from_split
from .gns import GNS, PHASE_HEADS, GNSConfig
from .rollout import constant_velocity_rollout, rollout

__all__ = ["GNS", "GNSConfig", "PHASE_HEADS", "Case", "dalpha_std_from_split", "rollout",
           "constant_velocity_rollout"]
