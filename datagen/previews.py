"""Preview images of a generated dataset: first and last frame, coloured by phase, with a
legend (the time, each phase's colour and rest density)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchmix import io as tio

PREVIEW_DIR = "previews"
RESOLUTION = (480, 320)


def render_previews(out: Path, entries: Sequence[dict], meta: dict) -> list[Path]:
    """Render frames 0 and T-1 of the given train trajectories to ``out/previews/*.png``.

    Uses :func:`torchmix.render.render` (fluid coloured by volume fractions, walls grey)
    and :func:`torchmix.render.annotate` (a caption band: the frame's time and a legend of
    the trajectory's phases with their rest densities). Returns the written paths.
    """
    from torchmix import render

    bounds = np.asarray(meta["bounds"], np.float64)
    lo, hi = bounds[:, 0], bounds[:, 1]
    T = meta["sequence_length"]
    frame_dt = float(meta["frame_dt"])
    made = []
    for e in entries:
        traj = tio.read_trajectory(out, "train", e["key"], frames=[0, T - 1])
        nf = e["fluid_count"]
        ac = traj.get("active_count")  # growing sets: only the active rows are fluid
        legend = render.phase_legend(traj["attrs"]["densities"])
        for t, label in ((0, "first"), (1, "last")):
            x = traj["position"][t]
            n = nf if ac is None else int(ac[t])
            img = render.render(
                x[:n], traj["volume_fraction"][t, :n], bounds=(lo, hi),
                resolution=RESOLUTION, radius=0.5 * float(meta["dx"]),
                boundary_x=x[nf:] if len(x) > nf else None,
            )
            frame = 0 if t == 0 else T - 1
            img = render.annotate(img, title=f"{e['family']}, t = {frame * frame_dt:.3g} s",
                                  legend=legend)
            made.append(render.save_png(img, out / PREVIEW_DIR /
                                        f"train_{e['key']}_{e['family']}_{label}.png"))
    return [Path(p) for p in made]
