"""Figures from a recording, in the style of the paper's Fig. 6 and 7.

``fig6.png``: (a) x and (b) y of the desired, reference (model) and actual (robot) COM
with the reference ZMP and both soles over time (whole-body runs: also PyBullet's COM and
the centre of pressure of its contact forces), (c) the COM height desired / reference
/ actual with the reachable limits, (d) both knee angles. Also each panel on its own,
the sagittal path (COM height over forward position) and the ground path (COM and
footprints in the xy plane).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from minihumanoid.runtime.telemetry.recording import Recording, read_recording  # noqa: E402

STYLE = {
    "desired": {"color": "0.55", "linestyle": "--", "linewidth": 1.2, "label": "desired $^d p_G$"},
    "ref": {"color": "tab:blue", "linewidth": 1.6, "label": "reference $^{ref} p_G$ (model)"},
    "actual": {"color": "tab:red", "linewidth": 1.2, "label": "actual $p_G$ (robot)"},
    "zmp": {"color": "tab:green", "linewidth": 0.9, "label": "reference ZMP"},
    "left": {"color": "tab:purple", "linewidth": 0.9, "linestyle": ":", "label": "left sole"},
    "right": {"color": "tab:orange", "linewidth": 0.9, "linestyle": ":", "label": "right sole"},
    # whole-body runs: PyBullet's own (the ground truth beside the estimate and the command)
    "true_com": {"color": "k", "linewidth": 0.9, "linestyle": "-.", "label": "true $p_G$ (PyBullet)"},
    "cop": {"color": "tab:olive", "linewidth": 0.7, "alpha": 0.8, "label": "true COP (contact forces)"},
}


def _series(rec: Recording) -> dict[str, np.ndarray]:
    names = rec.messages["joints"][0].name
    q = rec.column("joints", "q")
    return {
        "t": rec.column("com", "t"),
        "desired": rec.column("com", "desired"),
        "ref": rec.column("com", "ref"),
        "actual": rec.column("com", "actual"),
        "zmp": rec.column("com", "zmp_ref"),
        "left": rec.column("feet", "left"),
        "right": rec.column("feet", "right"),
        "left_knee": q[:, names.index("left_knee")],
        "right_knee": q[:, names.index("right_knee")],
    } | _ground_truth(rec)


def _ground_truth(rec: Recording) -> dict[str, np.ndarray]:
    """PyBullet's COM and centre of pressure per cycle (whole-body runs; the ``sim``
    samples after the walk's are the safe stop's); empty otherwise."""
    n, sim = len(rec.messages["com"]), rec.messages.get("sim", [])
    if len(sim) < n:
        return {}
    out = {"true_com": rec.column("sim", "com")[:n]}
    if sim[0].cop is not None or any(m.cop is not None for m in sim[:n]):
        out["cop"] = np.array([m.cop if m.cop is not None else (np.nan, np.nan) for m in sim[:n]])
    return out


def _title(rec: Recording) -> str:
    if "scenario" in rec.metadata:  # a lockstep run
        scenario = rec.scenario()
        name, coupling, k, c, rate = (scenario[key] for key in ("name", "coupling", "K", "C", "rate_hz"))
    else:  # the daemon's, recorded by `minihumanoid record`: its configuration file
        import tomllib

        from minihumanoid.controllers.params import resolve

        config = tomllib.loads(rec.metadata.get("config", {}).get("toml", ""))
        table = dict(config.get("controller", {}))
        try:  # the tree it ran with: its preset under the file's keys
            controller = resolve(table.pop("preset", "whole_body"), table)
        except ValueError:  # a file of another version (minihumanoid.schema.SchemaError): the defaults
            controller = resolve("whole_body")
        name = f"daemon ({rec.metadata.get('config', {}).get('robot', 'minihumanoid')})"
        coupling, k, c = controller.coupling, controller.K, controller.C
        rate = config.get("loop", {}).get("rate_hz", controller.rate_hz)
    return f"{name} — coupling {coupling}, K = diag {k[0]:g}, C = diag {c[0]:g}, {rate:g} Hz"


def _panel_axis(ax: plt.Axes, s: dict[str, np.ndarray], axis: int, label: str) -> None:
    t = s["t"]
    ax.plot(t, s["left"][:, axis], **STYLE["left"])
    ax.plot(t, s["right"][:, axis], **STYLE["right"])
    ax.plot(t, s["zmp"][:, axis], **STYLE["zmp"])
    if "cop" in s:
        ax.plot(t, s["cop"][:, axis], **STYLE["cop"])
    ax.plot(t, s["desired"][:, axis], **STYLE["desired"])
    ax.plot(t, s["ref"][:, axis], **STYLE["ref"])
    ax.plot(t, s["actual"][:, axis], **STYLE["actual"])
    if "true_com" in s:
        ax.plot(t, s["true_com"][:, axis], **STYLE["true_com"])
    ax.set_ylabel(label)


def _panel_height(ax: plt.Axes, s: dict[str, np.ndarray], limits: tuple[float, float] | None) -> None:
    t = s["t"]
    if limits is not None:
        for value, name in zip(
            limits, ("lowest reachable", "highest reachable (straight knees)"), strict=True
        ):
            ax.axhline(value, color="k", linewidth=0.8, linestyle="-.", alpha=0.6)
            ax.annotate(name, (t[0], value), textcoords="offset points", xytext=(4, 3), fontsize=7, alpha=0.8)
    ax.plot(t, s["desired"][:, 2], **STYLE["desired"])
    ax.plot(t, s["ref"][:, 2], **STYLE["ref"])
    ax.plot(t, s["actual"][:, 2], **STYLE["actual"])
    if "true_com" in s:
        ax.plot(t, s["true_com"][:, 2], **STYLE["true_com"])
    ax.set_ylabel("COM height z (m)")


def _panel_knees(ax: plt.Axes, s: dict[str, np.ndarray]) -> None:
    ax.plot(s["t"], s["left_knee"], color="tab:purple", linewidth=1.1, label="left knee")
    ax.plot(s["t"], s["right_knee"], color="tab:orange", linewidth=1.1, label="right knee")
    ax.axhline(0.0, color="k", linewidth=0.8, linestyle="-.", alpha=0.6)
    ax.set_ylabel("knee angle (rad)")


def _finish(
    fig: plt.Figure, ax: plt.Axes, xlabel: str, ylabel: str | None, title: str, ncol: int = 1
) -> plt.Figure:
    """The finish every single-panel figure shares: labels, grid, legend, title, layout."""
    ax.set_xlabel(xlabel)
    if ylabel is not None:
        ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=ncol)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def _mark_events(axes: list, rec: Recording) -> None:
    """Command changes as thin vertical lines; a fault (the run stopped) in red."""
    for event in rec.messages.get("events", []):
        if event.kind == "command" and event.t > 0:
            for ax in axes:
                ax.axvline(event.t, color="0.75", linewidth=0.7, zorder=0)
        elif event.kind == "fault":
            for ax in axes:
                ax.axvline(event.t, color="tab:red", linewidth=1.0, linestyle="--")
            axes[0].annotate(
                "fault: " + event.message.split(";")[0],
                (event.t, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(-4, -12),
                textcoords="offset points",
                ha="right",
                fontsize=7,
                color="tab:red",
            )


def _limits(rec: Recording) -> tuple[float, float] | None:
    import json

    text = rec.metadata.get("config", {}).get("com_height_range_m")
    return tuple(json.loads(text)) if text else None  # type: ignore[return-value]


def write_figures(recording_path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the PNGs for a recording into ``out_dir``; returns their paths."""
    return draw_figures(read_recording(recording_path), out_dir)


def draw_figures(rec: Recording, out_dir: str | Path) -> list[Path]:
    """Write the PNGs for a recording that has been read; returns their paths."""
    if "com" not in rec.messages or "joints" not in rec.messages:
        raise ValueError("no com/joints telemetry to plot")
    s = _series(rec)
    limits = _limits(rec)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig: plt.Figure, name: str) -> None:
        path = out / name
        fig.savefig(path, dpi=130)
        plt.close(fig)
        written.append(path)

    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    _panel_axis(axes[0], s, 0, "(a) x (m)")
    _panel_axis(axes[1], s, 1, "(b) y (m)")
    _panel_height(axes[2], s, limits)
    axes[2].set_ylabel("(c) COM height z (m)")
    _panel_knees(axes[3], s)
    axes[3].set_ylabel("(d) knee angle (rad)")
    axes[3].set_xlabel("time (s)")
    _mark_events(list(axes), rec)
    axes[0].legend(loc="upper left", fontsize=7, ncol=3)
    axes[2].legend(loc="upper right", fontsize=7, ncol=3, framealpha=0.9)
    axes[3].legend(loc="upper right", fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(_title(rec), fontsize=10)
    fig.tight_layout()
    save(fig, "fig6.png")

    for name, draw in (
        ("com_x.png", lambda ax: _panel_axis(ax, s, 0, "x (m)")),
        ("com_y.png", lambda ax: _panel_axis(ax, s, 1, "y (m)")),
        ("com_z.png", lambda ax: _panel_height(ax, s, limits)),
        ("knees.png", lambda ax: _panel_knees(ax, s)),
    ):
        fig, ax = plt.subplots(figsize=(10, 3.6))
        draw(ax)
        _mark_events([ax], rec)
        save(_finish(fig, ax, "time (s)", None, _title(rec), ncol=3), name)

    fig, ax = plt.subplots(figsize=(10, 3.8))
    for key in ("desired", "ref", "actual"):
        ax.plot(s[key][:, 0], s[key][:, 2], **STYLE[key])
    if limits is not None:
        for value in limits:
            ax.axhline(value, color="k", linewidth=0.8, linestyle="-.", alpha=0.6)
    save(
        _finish(fig, ax, "forward position x (m)", "COM height z (m)", "sagittal path — " + _title(rec)),
        "sagittal.png",
    )

    fig, ax = plt.subplots(figsize=(7, 7))
    for side in ("left", "right"):
        ax.plot(s[side][:, 0], s[side][:, 1], **STYLE[side])
    ax.plot(s["zmp"][:, 0], s["zmp"][:, 1], **STYLE["zmp"])
    for key in ("desired", "ref", "actual"):
        ax.plot(s[key][:, 0], s[key][:, 1], **STYLE[key])
    ax.set_aspect("equal", adjustable="datalim")
    save(_finish(fig, ax, "x (m)", "y (m)", "ground path — " + _title(rec)), "xy_path.png")
    return written
