"""Pictures of a registration with matplotlib, headless (the Agg backend, no display).

* `plot_registration`: the registered matching surface coloured by displacement
  magnitude, the point cloud, the estimated nodal forces as arrows, and the
  initial boundary ghosted;
* `plot_convergence`: objective and projected-gradient norm per iteration;
* `plot_forces`: force components over the steps of a sequence, with the truth;
* `plot_target_errors`: the target registration errors of several methods side by
  side: their distributions, and each target's error by the last method against
  the one of least mean error among the others.

Lengths are drawn in whatever unit the arrays are given in (``unit`` labels them).
"""

from __future__ import annotations

import itertools
import os
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)  # never a window, whatever MPLBACKEND says
    import matplotlib.pyplot as plt

    return plt


def plot_registration(path: str | os.PathLike, points: np.ndarray, displacement: np.ndarray,
                      matching: np.ndarray, boundary: np.ndarray | None = None,
                      cloud: np.ndarray | None = None, nodal_forces: np.ndarray | None = None,
                      unit: str = "m", title: str | None = None, max_points: int = 1500,
                      colour_label: str = "displacement magnitude", max_arrows: int = 150
                      ) -> Path:
    """Draw the registered surface, the cloud and the forces.

    Args:
        points: (n, 3) reference node coordinates (with a rigid pre-alignment, the
            rest shape moved by it: the colour is then the elastic displacement).
        displacement: (n, 3) displacement (positions = points + displacement).
        matching: (k, 3) triangles of the matching surface (coloured, deformed).
        boundary: (b, 3) triangles of the whole boundary, drawn ghosted at rest.
        cloud: (m, 3) observed points (at most ``max_points`` of them drawn).
        nodal_forces: (n, 3) in N; drawn as arrows where non-zero (the ``max_arrows``
            largest), scaled so that the largest is a sixth of the body's size.
        colour_label: what the colour bar measures (in ``unit``).
    """
    plt = _pyplot()
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    points = np.asarray(points, float)
    u = np.nan_to_num(np.asarray(displacement, float))
    x = points + u
    mag = np.linalg.norm(u, axis=1)
    fig = plt.figure(figsize=(8, 6.5))
    # artists drawn in the order added (matplotlib's depth sort hides the cloud)
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    if boundary is not None and len(boundary):
        ghost = Poly3DCollection(points[np.asarray(boundary)], facecolor=(0.6, 0.6, 0.6, 0.06),
                                 edgecolor=(0.4, 0.4, 0.4, 0.08), linewidths=0.2)
        ghost.set_zorder(1)
        ax.add_collection3d(ghost)
    tri = np.asarray(matching)
    vmax = float(mag.max()) if mag.max() > 0 else 1.0
    cmap = plt.get_cmap("viridis")
    face = mag[tri].mean(axis=1) / vmax
    surf = Poly3DCollection(x[tri], facecolor=cmap(face), edgecolor=(0, 0, 0, 0.15),
                            linewidths=0.2, alpha=0.9)
    surf.set_zorder(2)
    ax.add_collection3d(surf)
    if cloud is not None and len(cloud):
        c = np.asarray(cloud, float)
        if len(c) > max_points:
            c = c[np.random.default_rng(0).choice(len(c), max_points, replace=False)]
        # white, outlined: seen on every colour of the map, and in greyscale
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=5, c="white", edgecolors="black",
                   linewidths=0.3, depthshade=False, label="point cloud", zorder=3)
    extent = float(np.ptp(points, axis=0).max()) or 1.0
    if nodal_forces is not None:
        f = np.nan_to_num(np.asarray(nodal_forces, float))
        norm = np.linalg.norm(f, axis=1)
        on = np.flatnonzero(norm > 0)
        if len(on):
            # a distributed load on hundreds of nodes is a forest: its largest arrows
            on = on[np.argsort(norm[on])[::-1][:max_arrows]]
            fmax = float(norm[on].max())
            scale = extent / 6 / fmax
            a = x[on]
            shown = "" if len(on) == int(np.count_nonzero(norm)) else (
                f", the {len(on)} largest of {int(np.count_nonzero(norm))}")
            ax.quiver(a[:, 0], a[:, 1], a[:, 2], *(scale * f[on]).T, color="tab:red",
                      linewidth=1.2, arrow_length_ratio=0.25, zorder=4,
                      label=f"nodal forces (longest {fmax:.3g} N{shown})")
    lo, hi = x.min(axis=0), x.max(axis=0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))  # (matplotlib's default squashes z by a quarter)
    for setter, name in ((ax.set_xlabel, "x"), (ax.set_ylabel, "y"), (ax.set_zlabel, "z")):
        setter(f"{name} ({unit})", labelpad=8)
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):  # (metres' long labels would touch)
        axis.set_major_locator(MaxNLocator(5))
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, shrink=0.6, pad=0.12, label=f"{colour_label} ({unit})")
    if title:
        ax.set_title(title)
    if cloud is not None or nodal_forces is not None:
        ax.legend(loc="upper left", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_convergence(path: str | os.PathLike, history: Sequence, title: str | None = None,
                     xlabel: str = "iteration", rms: Sequence[float] | None = None,
                     rms_target: float | None = None, unit: str = "m") -> Path:
    """Objective and projected-gradient norm per iteration (log scale), and the RMS
    distance of the cloud when given (with the level a noise stop aims at).

    Args:
        history: `liverreg.Iteration` objects, or dicts with ``objective`` and
            ``gradient_norm``.
        xlabel: what an entry of ``history`` is (e.g. a linearised step).
        rms: RMS distance per iteration, in ``unit`` (a third panel).
        rms_target: the RMS distance the stop aimed at, in ``unit`` (a line there).
    """
    plt = _pyplot()
    from matplotlib.ticker import LogLocator, MaxNLocator

    def get(h, k):
        return h[k] if isinstance(h, dict) else getattr(h, k)

    obj = np.array([get(h, "objective") for h in history], float)
    grad = np.array([get(h, "gradient_norm") for h in history], float)
    panels = [(obj, "objective Φ (SI: m², misfit + regularisation)"),
              (grad, "projected gradient norm (L-BFGS-B's variable)")]
    if rms is not None and len(rms):
        panels.append((np.asarray(rms, float), f"RMS distance ({unit})"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.5))
    for ax, (y, label) in zip(axes, panels, strict=True):
        ax.semilogy(np.arange(len(y)), np.where(y > 0, y, np.nan), "o-", ms=3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if len(y) == 1:  # (no range to find integer ticks in)
            ax.set_xlim(-1, 1)
            ax.set_xticks([0])
        good = y[np.isfinite(y) & (y > 0)]
        if len(good) and good.max() < 10 * good.min():  # less than a decade: 1, 2, 5
            ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    if rms_target is not None and len(panels) == 3:
        axes[2].axhline(rms_target, color="tab:red", ls="--", lw=1,
                        label=f"the stop's level {rms_target:.3g} {unit}")
        axes[2].legend(fontsize=7)
    if title:  # (a stop reason is long: wrapped to the figure's width, not cut)
        fig.suptitle(textwrap.fill(title, 55 * len(panels)), fontsize=9)
    return _save(plt, fig, path)


def plot_forces(path: str | os.PathLike, forces: np.ndarray, truth: np.ndarray | None = None,
                steps: np.ndarray | None = None, title: str | None = None) -> Path:
    """Force components (N) over the steps of a sequence, the truth dashed when given."""
    plt = _pyplot()
    forces = np.asarray(forces, float).reshape(-1, 3)
    steps = np.arange(len(forces)) if steps is None else np.asarray(steps)
    fig, ax = plt.subplots(figsize=(7, 4))
    # a marker each as well as a colour: told apart in greyscale and by colour-blind eyes
    colors = ("tab:orange", "tab:purple", "tab:blue", "black")
    markers = ("s", "^", "D", "o")
    comps = [forces[:, 0], forces[:, 1], forces[:, 2], np.linalg.norm(forces, axis=1)]
    for y, name, col, mk in zip(comps, ("fx", "fy", "fz", "|F|"), colors, markers,
                                strict=True):
        ax.plot(steps, y, "-", marker=mk, ms=4, color=col, label=f"{name} estimated")
    if truth is not None:
        truth = np.asarray(truth, float).reshape(-1, 3)
        if len(truth) != len(forces):
            raise ValueError(f"the truth has {len(truth)} rows for {len(forces)} steps")
        tc = [truth[:, 0], truth[:, 1], truth[:, 2], np.linalg.norm(truth, axis=1)]
        for y, name, col, mk in zip(tc, ("fx", "fy", "fz", "|F|"), colors, markers,
                                    strict=True):
            ax.plot(steps, y, "--", marker=mk, ms=5, mfc="none", color=col, alpha=0.8,
                    label=f"{name} true")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if len(steps) == 1:  # (no range to find integer ticks in)
        ax.set_xlim(steps[0] - 1, steps[0] + 1)
        ax.set_xticks([steps[0]])
    ax.set_xlabel("step")
    ax.set_ylabel("force (N)")
    ax.grid(True, alpha=0.3)
    # beside the axes, never over the curves
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if title:
        ax.set_title(textwrap.fill(title, 70), fontsize=10)
    return _save(plt, fig, path)


def plot_target_errors(path: str | os.PathLike, errors: dict[str, np.ndarray],
                       unit: str = "m", title: str | None = None) -> Path:
    """Target registration errors of several methods, side by side.

    Left, each method's cumulative distribution over the targets (its mean in the
    legend); right, each target's error by the last method (the registration) against
    the other method of least mean error (its strongest baseline): below the
    diagonal, closer.

    Args:
        errors: method label -> (k,) errors of the same k targets, in ``unit``; in
            the order to compare, the registration last.
    """
    if not errors:
        raise ValueError("plot_target_errors needs at least one method")
    arrays = {m: np.asarray(e, float).ravel() for m, e in errors.items()}
    sizes = {len(e) for e in arrays.values()}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(f"every method needs an error for each of the same targets, got "
                         f"{ {m: len(e) for m, e in arrays.items()} }")
    plt = _pyplot()
    pair = len(arrays) >= 2
    fig, axes = plt.subplots(1, 2 if pair else 1, figsize=(9.5 if pair else 5, 4))
    ax = axes[0] if pair else axes
    for (m, e), style in zip(arrays.items(), itertools.cycle(("-", "--", "-.", ":")),
                             strict=False):
        x = np.sort(e)  # (a line style each: a method that ends where another does is seen)
        ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", ls=style,
                label=f"{m}: mean {e.mean():.3g}")
    ax.set_xlabel(f"target registration error ({unit})")
    ax.set_ylabel("fraction of targets")
    ax.set_xlim(left=0)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if pair:
        name, e = list(arrays.items())[-1]
        base = min(list(arrays)[:-1], key=lambda m: arrays[m].mean())
        b = arrays[base]
        ax = axes[1]
        top = max(b.max(), e.max()) * 1.05 or 1.0
        ax.plot([0, top], [0, top], "k--", lw=0.8)
        ax.scatter(b, e, s=8)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_aspect("equal")
        from matplotlib.ticker import MaxNLocator

        for axis in (ax.xaxis, ax.yaxis):  # (metres' long labels would overlap)
            axis.set_major_locator(MaxNLocator(5))
        ax.set_xlabel(f"{base}: error ({unit})")
        ax.set_ylabel(f"{name}: error ({unit})")
        # within round-off of each other: equal (a registration that kept the baseline)
        tol = 1e-9 * max(float(top), 1e-300)
        better, worse = int(np.sum(e < b - tol)), int(np.sum(e > b + tol))
        same = len(e) - better - worse
        ax.set_title(f"per target: {better} of {len(e)} closer, {worse} farther"
                     + (f", {same} equal" if same else ""), fontsize=9)
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(plt, fig, path)


def _save(plt, fig, path: str | os.PathLike) -> Path:
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = ["plot_convergence", "plot_forces", "plot_registration", "plot_target_errors"]
