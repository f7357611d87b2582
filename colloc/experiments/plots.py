"""PNG figures of the scenario runs, after the paper's Figs. 7-10 (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_UNIT_COLOURS = ("tab:green", "tab:blue", "tab:orange", "tab:purple")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_sensors(ax, result, scale_m=0.5):
    """The observers as the survey placed them: a triangle and a heading arrow each."""
    for j, uid in enumerate(result["observers"]):
        s = result.get("survey", {}).get(str(uid))
        if s is None:
            continue
        x, y, phi = s["pose"]
        colour = _UNIT_COLOURS[j % 4]
        ax.plot([x], [y], "^", ms=10, color=colour, mec="k")
        ax.annotate("", (x + scale_m * np.cos(phi), y + scale_m * np.sin(phi)), (x, y),
                    arrowprops={"arrowstyle": "->", "color": colour})


def stationary(result: dict, out_dir) -> list[str]:
    """Fig. 7 (map: the sensors, the marks and one estimate per unit and position) and
    Figs. 8-9 (single-placement error against distance, sensor k vs collaborative)."""
    plt, out = _plt(), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [p for p in result["positions"] if p["placements"]]
    obs = result["observers"]
    reliable = result["summary"]["reliable_m"]
    files = []
    fig, ax = plt.subplots(figsize=(11, 4))
    truth = np.array([p["true_xy_m"] for p in rows])
    ax.plot(truth[:, 0], truth[:, 1], "k+", ms=8, label="mark (ground truth)")
    for j, uid in enumerate(obs):
        est = np.array([p["individual_xy_m"][j] for p in rows])
        ax.plot(est[:, 0], est[:, 1], ".", color=_UNIT_COLOURS[j % 4], label=f"sensor {uid}")
    col = np.array([p["collaborative_xy_m"] for p in rows])
    ax.plot(col[:, 0], col[:, 1], ".", color="tab:red", label="collaborative")
    _draw_sensors(ax, result)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title(f"One placement per position, sensors as surveyed (cf. Fig. 7; "
                 f"{result['mode']} mode)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), fontsize=8, ncol=4)
    fig.tight_layout()
    files.append(str(out / "stationary_map.png"))
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)
    for j, uid in enumerate(obs):
        fig, ax = plt.subplots(figsize=(10, 4))
        dist = np.array([p["distance_m"][j] for p in rows])
        ind = np.array([p["individual_single_error_m"][j] for p in rows]) * 1000
        colerr = np.array([p["collaborative_single_error_m"] for p in rows]) * 1000
        w = 0.04
        ax.bar(dist - w / 2, ind, w, color=_UNIT_COLOURS[j % 4], label=f"sensor {uid}")
        ax.bar(dist + w / 2, colerr, w, color="tab:red", label="collaborative")
        ax.axvline(reliable, color="k", ls="--", lw=1)
        ax.text(reliable + 0.05, ax.get_ylim()[1] * 0.9, f"{reliable:g} m", fontsize=8)
        ax.set_xlabel(f"distance from sensor {uid} (m)")
        ax.set_ylabel("position error, one placement (mm)")
        ax.set_title(f"Errors of sensor {uid} and collaborative (cf. Figs. 8-9; "
                     f"{result['mode']} mode)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        files.append(str(out / f"stationary_errors_sensor{uid}.png"))
        fig.savefig(files[-1], dpi=100)
        plt.close(fig)
    return files


def track(result: dict, out_dir) -> list[str]:
    """Fig. 10: the moving landmark's path, each unit's and the fused estimates."""
    plt, out = _plt(), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr = result["track"]
    fig, ax = plt.subplots(figsize=(10, 4))
    truth = np.array(tr["truth"])
    ax.plot(truth[:, 1], truth[:, 2], "k-", lw=1, label="ground truth")
    for j, uid in enumerate(result["observers"]):
        pts = np.array(tr["individual"][uid] or np.zeros((0, 3)))
        if len(pts):
            ax.plot(pts[:, 1], pts[:, 2], ".", ms=2, color=_UNIT_COLOURS[j % 4],
                    label=f"sensor {uid}")
    eng = np.array(tr["engine"] or np.zeros((0, 3)))
    if len(eng):
        ax.plot(eng[:, 1], eng[:, 2], ".", ms=2, color="tab:red", label="fused (engine)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Moving landmark on a zig-zag path (cf. Fig. 10)")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = str(out / "track.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return [path]


def swarm(result: dict, out_dir) -> list[str]:
    plt, out = _plt(), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = {k: v for k, v in result["per_unit"].items() if v.get("position_rmse_m") is not None}
    fig, ax = plt.subplots(figsize=(8, 4))
    ids = sorted(rows, key=int)
    ax.bar(ids, [rows[i]["position_rmse_m"] * 1000 for i in ids], color="tab:blue")
    ax.set_xlabel("unit")
    ax.set_ylabel("position RMSE (mm)")
    ax.set_title(f"{result['scenario']}: {result['units']} units, {result['duration_s']:g} s")
    fig.tight_layout()
    path = str(out / "swarm_rmse.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return [path]
