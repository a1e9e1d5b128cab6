"""torchmix.export: exporters of torchmix trajectory datasets to other ecosystems.

* :mod:`torchmix.export.lerobot` - LeRobot datasets (``torchmix export lerobot``; needs
  the optional extra ``pip install 'torchmix[lerobot]'``, imported only when used).
* :mod:`torchmix.export.lagrangebench` - LagrangeBench 0.2.0 datasets
  (``torchmix export lagrangebench``; h5py and numpy only).

Command line: ``torchmix export FORMAT ...`` or ``python -m torchmix.export FORMAT ...``.
"""

from __future__ import annotations

__all__ = ["FORMATS"]

FORMATS = ("lerobot", "lagrangebench")
"""Export formats (sub-commands of ``torchmix export``)."""
