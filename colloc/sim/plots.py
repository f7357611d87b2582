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


def stationary(result: dict, out_dir) -> list[str]:
    """Fig. 7 (map of estimates) and Figs. 8-9 (error per position, unit k vs collaborative)."""
    plt, out = _plt(), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [p for p in result["positions"] if p["placements"]]
    obs = result["observers"]
    reliable = result["summary"]["reliable_m"]
    files = []
    fig, ax = plt.subplots(figsize=(10, 4))
    truth = np.array([p["true_xy_m"] for p in rows])
    ax.plot(truth[:, 0], truth[:, 1], "k+", ms=8, label="ground truth")
    for j, uid in enumerate(obs):
        est = np.array([p["individual_xy_m"][j] for p in rows])
        ax.plot(est[:, 0], est[:, 1], ".", color=_UNIT_COLOURS[j % 4], label=f"sensor {uid}")
    col = np.array([p["collaborative_xy_m"] for p in rows])
    ax.plot(col[:, 0], col[:, 1], ".", color="tab:red", label="collaborative")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title("Individual and collaborative position estimates (cf. Fig. 7)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    files.append(str(out / "stationary_map.png"))
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)
    order = np.argsort([max(p["distance_m"]) for p in rows])
    dist = np.array([max(rows[i]["distance_m"]) for i in order])
    x = np.arange(len(order))
    for j, uid in enumerate(obs):
        fig, ax = plt.subplots(figsize=(10, 4))
        ind = np.array([rows[i]["individual_error_m"][j] for i in order]) * 1000
        colerr = np.array([rows[i]["collaborative_error_m"] for i in order]) * 1000
        ax.bar(x - 0.2, ind, 0.4, color=_UNIT_COLOURS[j % 4], label=f"sensor {uid}")
        ax.bar(x + 0.2, colerr, 0.4, color="tab:red", label="collaborative")
        cut = int(np.searchsorted(dist, reliable))
        ax.axvline(cut - 0.5, color="k", ls="--", lw=1)
        ax.text(cut - 0.4, ax.get_ylim()[1] * 0.9, f"{reliable:g} m", fontsize=8)
        ax.set_yscale("log")
        ax.set_xlabel("landmark position, by distance from the farther unit")
        ax.set_ylabel("RMS position error (mm)")
        ax.set_title(f"Errors of sensor {uid} and collaborative (cf. Figs. 8-9)")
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
