"""Heat maps of a ``minihumanoid study``: one PNG a figure of merit, K_xy across, K_z up,
a panel for each value of the other axes (friction, the asymmetric VLF's factor, and the
dampings where they were gridded rather than derived from K). A cell whose run fell shows
the figure it reached with the time of the fall."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# (column, title, unit scale, format, colour map): what the paper's future work asks about
MAPS = (
    ("survived", "walked to the end (1) or fell (0)", 1.0, "{:.0f}", "RdYlGn"),
    ("true_speed_fraction", "true speed at the limit / command", 1.0, "{:.2f}", "viridis"),
    ("model_speed_fraction", "model's speed at the limit / command", 1.0, "{:.2f}", "viridis"),
    ("stance_slip_mean_mm", "stance sole slip per step (mm)", 1.0, "{:.1f}", "magma_r"),
    ("stance_knee_median_rad", "stance knee at the limit, median (rad)", 1.0, "{:.3f}", "cividis_r"),
    ("true_com_z_below_reach_m", "true COM height below the reach (mm)", 1e3, "{:.1f}", "cividis_r"),
    ("model_above_robot_m", "model's height above the robot (mm)", 1e3, "{:.1f}", "plasma"),
)


def map_axes(rows: Sequence[dict], gridded: Sequence[str]) -> tuple[str, str | None, list[str]]:
    """(across, up, panels): K_xy across and K_z up where they vary; otherwise the first
    gridded axes that do; every other varying axis a panel."""
    varying = [a for a in gridded if len({r[a] for r in rows}) > 1]
    across = "K_xy" if "K_xy" in varying else (varying[0] if varying else "K_xy")
    rest = [a for a in varying if a != across]
    up = "K_z" if "K_z" in rest else (rest[0] if rest else None)
    return across, up, [a for a in rest if a != up]


UNITS = {"K_xy": "s^-2", "K_z": "s^-2", "C_xy": "s^-1", "C_z": "s^-1", "push_x_ns": "N s", "push_y_ns": "N s"}


def heat_maps(rows: Sequence[dict], gridded: Sequence[str], out_dir: Path, title: str) -> list[Path]:
    """Write ``study-<figure>.png`` for each figure of merit; returns the paths."""
    across, up, split = map_axes(rows, gridded)
    xs = sorted({r[across] for r in rows})
    ys = sorted({r[up] for r in rows}) if up else [None]
    panels = list(itertools.product(*[sorted({r[a] for r in rows}) for a in split])) or [()]
    paths = []
    for column, label, scale, fmt, cmap in MAPS:
        size = (max(5.0, 1.5 + 1.0 * len(xs) * len(panels)), max(3.2, 1.6 + 0.75 * len(ys)))
        fig, axes = plt.subplots(1, len(panels), figsize=size, squeeze=False, layout="constrained")
        values_all = [r[column] for r in rows if r[column] is not None]
        if not values_all:
            plt.close(fig)
            continue
        low, high = float(np.min(values_all)) * scale, float(np.max(values_all)) * scale
        for ax, panel in zip(axes[0], panels, strict=True):
            grid = np.full((len(ys), len(xs)), np.nan)
            notes = [["" for _ in xs] for _ in ys]
            for r in rows:
                if any(r[a] != v for a, v in zip(split, panel, strict=True)):
                    continue
                i, j = ys.index(r[up] if up else None), xs.index(r[across])
                value = r[column]
                if value is not None:
                    grid[i, j] = float(value) * scale
                    notes[i][j] = fmt.format(float(value) * scale)
                if not r["survived"]:
                    notes[i][j] += f"\nfell {r['walked_s']:.1f} s"
            image = ax.imshow(grid, origin="lower", cmap=cmap, vmin=low, vmax=high if high > low else low + 1)
            for i, j in itertools.product(range(len(ys)), range(len(xs))):
                ax.text(j, i, notes[i][j], ha="center", va="center", fontsize=7)
            ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
            ax.set_xlabel(f"{across} ({UNITS[across]})" if across in UNITS else across)
            if up:
                ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
                ax.set_ylabel(f"{up} ({UNITS[up]})" if up in UNITS else up)
            else:
                ax.set_yticks([])
            named = ", ".join(f"{a} {v:g}" for a, v in zip(split, panel, strict=True))
            ax.set_title(named or title, fontsize=9)
        fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8)
        fig.suptitle(f"{title}: {label}", fontsize=10)
        path = out_dir / f"study-{column}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
