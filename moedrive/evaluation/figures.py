"""The figures of the demo and the study: drawn on one pyplot (:func:`pyplot`), rendered in memory, then written
through moedrive's one atomic writer."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from moedrive.subsets import EXPERT_COLOURS, SUBSET_TITLES, SUBSETS


def save_figure(fig: Any, path: str | Path, **savefig: Any) -> Path:
    """Render the matplotlib ``fig`` to ``path`` (format from the suffix) atomically.

    A full disk keeps the previous image and raises :class:`moedrive.runs.FileWriteError`, one line naming the
    file; no partial PNG is ever left under the final name.
    """
    from moedrive.runs import atomic_write_bytes

    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", **savefig)
    return atomic_write_bytes(path, buffer.getvalue(), what="figure")


_FALLBACK = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178), (213, 94, 0)]


def expert_colour(name: str, index: int = 0) -> tuple[int, int, int]:
    return EXPERT_COLOURS.get(name, _FALLBACK[index % len(_FALLBACK)])


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (no display needed): the one way moedrive draws a figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_ds_vs_tau(points: Sequence[tuple[float, float, float]], path: Path) -> None:
    """Closed-loop Driving Score and Success Rate of GEMINUS against the threshold tau (the paper's Fig. 5)."""
    plt = pyplot()
    taus, ds, sr = zip(*sorted(points))
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.plot(taus, ds, "o-", label="Driving Score")
    ax.plot(taus, sr, "s--", label="Success Rate (%)")
    ax.set_xlabel("uncertainty threshold tau")
    ax.set_ylabel("score")
    ax.set_title("GEMINUS closed loop vs tau (embedded simulator)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_utilization_per_ability(
    utilization: Mapping[str, Mapping[str, float]], experts: list[str], path: Path
) -> None:
    """Stacked bars: share of closed-loop steps each expert drove, per ability (Table V, closed loop)."""
    plt = pyplot()
    groups = ["overall", *SUBSETS]
    fig, ax = plt.subplots(figsize=(8, 3.4), dpi=120)
    bottom = np.zeros(len(groups))
    for i, expert in enumerate(experts):
        values = np.array([utilization.get(g, {}).get(expert, 0.0) * 100 for g in groups])
        colour = np.array(expert_colour(expert, i)) / 255
        ax.bar(range(len(groups)), values, bottom=bottom, color=colour, edgecolor="white", label=expert)
        bottom += values
    ax.set_xticks(range(len(groups)), ["Overall"] + [SUBSET_TITLES[s] for s in SUBSETS], rotation=15)
    ax.set_ylabel("% of policy steps")
    ax.set_title("GEMINUS expert utilisation per ability (closed loop)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def draw_trajectories(
    image: np.ndarray,
    trajectories: Mapping[str, np.ndarray],
    chosen: str,
    meters_per_pixel: float,
    ego_pixel: tuple[float, float],
    scale: int = 3,
    title: str = "",
):
    """Every expert's predicted waypoints on the ego-aligned camera frame, the chosen one thick and outlined.

    The camera maps ego (forward, right) to (column, row) = ego_pixel + (forward, right) / meters_per_pixel.
    """
    from PIL import Image, ImageDraw

    canvas = Image.fromarray(image).resize((image.shape[1] * scale, image.shape[0] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(canvas)
    names = list(trajectories)
    ordered = [n for n in names if n != chosen] + [chosen]
    for name in ordered:
        points = np.vstack([[0.0, 0.0], np.asarray(trajectories[name])])
        pixels = [
            ((ego_pixel[0] + f / meters_per_pixel) * scale, (ego_pixel[1] + r / meters_per_pixel) * scale)
            for f, r in points
        ]
        colour = expert_colour(name, names.index(name))
        if name == chosen:
            draw.line(pixels, fill=(255, 255, 255), width=7)
        draw.line(pixels, fill=colour, width=4 if name == chosen else 2)
        for x, y in pixels[1:]:
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
    draw.rectangle([0, 0, canvas.width, 13], fill=(0, 0, 0))
    draw.text((3, 1), f"{title}  driving: {chosen}", fill=(255, 255, 255))
    return canvas


def qualitative_grid(panels: Sequence[Any], experts: list[str], path: Path) -> None:
    """One panel per ability plus a colour legend (the paper's Fig. 6)."""
    from PIL import Image, ImageDraw

    if not panels:
        return
    width, height = panels[0].size
    legend_h = 18
    grid = Image.new(
        "RGB", (width * 2 + 6, (height + 6) * ((len(panels) + 1) // 2) + legend_h), (255, 255, 255)
    )
    for i, panel in enumerate(panels):
        grid.paste(panel, ((i % 2) * (width + 6), (i // 2) * (height + 6) + legend_h))
    draw = ImageDraw.Draw(grid)
    x = 4
    for i, name in enumerate(experts):
        draw.rectangle([x, 4, x + 10, 14], fill=expert_colour(name, i))
        draw.text((x + 14, 3), name, fill=(0, 0, 0))
        x += 16 + 7 * len(name)
    buffer = io.BytesIO()
    grid.save(buffer, format=Path(path).suffix.lstrip(".").upper() or "PNG")
    from moedrive.runs import atomic_write_bytes

    atomic_write_bytes(path, buffer.getvalue(), what="figure")
