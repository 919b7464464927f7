"""Traversability map figures (paper Fig. 10, 14, 18): class maps with sub-grid outlines
and the Features layer, and height layers. Each function returns a matplotlib figure
(Agg backend); saving is the caller's."""

from __future__ import annotations

import numpy as np

from ..grids import CLASS_NAMES, GridSpec, MapSpec

__all__ = ["CLASS_COLORS", "data_xlim", "plot_class_maps", "plot_height_map", "subgrid_polygons",
           "traversability_figures"]

#: Colours of the classes UNKNOWN, TRAVERSABLE, ROUGH, OBSTACLE (in ``CLASS_NAMES`` order).
CLASS_COLORS = ("#d9d9d9", "#7fc97f", "#fdc086", "#e31a1c")


def data_xlim(observed, ms: MapSpec, margin: float = 1.0):
    """x range (m) of the cells the lasers saw, plus a margin (the full map if none)."""
    cols = np.nonzero(np.asarray(observed).any(axis=1))[0]
    if cols.size == 0:
        return ms.extent[0], ms.extent[1]
    lo = max(ms.extent[0], ms.x0 + cols[0] * ms.cell - margin)
    hi = min(ms.extent[1], ms.x0 + (cols[-1] + 1) * ms.cell + margin)
    short = (ms.extent[3] - ms.extent[2]) - (hi - lo)  # at least as wide as the map is tall
    if short > 0:
        lo, hi = lo - 0.5 * short, hi + 0.5 * short
        lo, hi = (ms.extent[0], hi + ms.extent[0] - lo) if lo < ms.extent[0] else (lo, hi)
        lo, hi = (lo - (hi - ms.extent[1]), ms.extent[1]) if hi > ms.extent[1] else (lo, hi)
    return max(lo, ms.extent[0]), hi


def plot_class_maps(panels, ms: MapSpec, xlim=None):
    """A figure of class maps, one panel per ``(title, classes, outlines or None[,
    features])`` (``classes``: ``(nx, ny)`` on ``ms``; ``outlines``: polygons such as
    :func:`subgrid_polygons`; ``features``: the Features layer, cells ``>= 0`` circled), in
    two columns, with the classes' legend. Returns the matplotlib figure (the caller saves
    and closes it)."""
    import textwrap

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    cmap = ListedColormap(CLASS_COLORS)
    xlim = (ms.extent[0], ms.extent[1]) if xlim is None else xlim
    ylim = (ms.extent[2], ms.extent[3])
    ncol = 2 if len(panels) > 1 else 1
    nrow = int(np.ceil(len(panels) / ncol))
    w = 7.0
    h = 0.86 * w * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]) + 1.1
    fig, axes = plt.subplots(nrow, ncol, figsize=(w * ncol + 0.6, h * nrow + 0.7), squeeze=False)
    has_feat = has_box = False
    for ax, (title, cls, boxes, *feat) in zip(axes.ravel(), panels):
        ax.imshow(np.asarray(cls).T, origin="lower", extent=ms.extent, cmap=cmap, vmin=-0.5,
                  vmax=3.5, interpolation="nearest", aspect="equal")
        if feat and feat[0] is not None and np.any(np.asarray(feat[0]) >= 0):
            i, j = np.nonzero(np.asarray(feat[0]) >= 0)  # Features layer: cells with a landmark
            ax.plot(ms.x0 + (i + 0.5) * ms.cell, ms.y0 + (j + 0.5) * ms.cell, "o", mfc="none",
                    mec="#2b2bd6", ms=9, mew=1.2)
            has_feat = True
        for poly in boxes or ():
            ax.add_patch(Polygon(poly, closed=True, fill=False, lw=0.7, ec="#222222", alpha=0.7))
            has_box = True
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_title("\n".join(textwrap.wrap(title, 80)), fontsize=9)
        ax.set_ylabel("y (m)")
        ax.set_xlabel("x (m)")
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    handles = [Patch(facecolor=c, edgecolor="k", lw=0.4, label=n) for c, n in zip(CLASS_COLORS, CLASS_NAMES)]
    if has_box:
        handles.append(Patch(fill=False, edgecolor="#222222", label="sub-grid world (at its anchor)"))
    if has_feat:
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="#2b2bd6", ms=9, mew=1.2,
                              label="SAM landmark estimate (Features layer)"))
    fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / (h * nrow + 0.7)))
    return fig


def plot_height_map(z, ms: MapSpec, title: str, xlim=None):
    """A figure of a height layer ``z`` (``(nx, ny)``, m; NaN: unknown) on ``ms``. Returns
    the figure."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xlim = (ms.extent[0], ms.extent[1]) if xlim is None else xlim
    fig, ax = plt.subplots(figsize=(10, 10 * (ms.extent[3] - ms.extent[2]) / (xlim[1] - xlim[0]) * 0.8 + 1))
    im = ax.imshow(np.asarray(z).T, origin="lower", extent=ms.extent, cmap="terrain",
                   interpolation="nearest", aspect="equal")
    fig.colorbar(im, ax=ax, label="z (m)", shrink=0.8)
    ax.set_xlim(*xlim)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    return fig


def subgrid_polygons(anchors, spec: GridSpec) -> list:
    """The outline (``(4, 2)`` corners, m) of a sub-grid world of ``spec`` at each finite
    anchor pose ``[x, y, psi]`` of ``anchors`` (``(K, 3)``; rows with NaN skipped)."""
    x0, x1, y0, y1 = spec.extent
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    out = []
    for a in np.asarray(anchors):
        if not np.all(np.isfinite(a)):
            continue
        c, s = np.cos(a[2]), np.sin(a[2])
        out.append(np.stack([a[0] + c * corners[:, 0] - s * corners[:, 1],
                             a[1] + s * corners[:, 0] + c * corners[:, 1]], 1))
    return out



def traversability_figures(ms: MapSpec, spec: GridSpec, truth_cls, observed, maps: dict, shared, shared0,
                           anchors_p, anchors_q, anchors_q0, csam_info: dict, agreement: float,
                           agreement0: float) -> dict:
    """The figures of ``jaxsam traversability``, by file name: ``maps.png`` (the truth on the
    cells the lasers saw; P's merged map per pose source ``maps["ekf" | "flat" | "imu"]``,
    the vertical-EKF one with its sub-grids at ``anchors_p``), ``shared_map.png`` (P's map,
    Q's sub-grids in P's frame after the joint solve (``shared``, ``anchors_q``) and before
    it (``shared0``, ``anchors_q0``), with their agreements with P) and ``z_layer.png``.
    ``csam_info``: :func:`jaxsam.simulation.road_csam.simulate_csam`'s ``info`` (alignment
    errors for the titles)."""
    from ..grids import UNKNOWN

    truth_show = np.where(observed, truth_cls, UNKNOWN)
    xlim = data_xlim(observed | (np.asarray(shared.classes) != UNKNOWN), ms)
    e0 = csam_info["alignment_first_rendezvous_error_xy_m_psi_deg"]
    e1 = csam_info["alignment_error_xy_m_psi_deg"]
    return {
        "maps.png": plot_class_maps([
            ("ground truth (cells the lasers saw)", truth_show, None),
            ("P's merged sub-grids at their re-solved C-SAM anchors (z, pitch: vertical EKF)",
             maps["ekf"].classes, subgrid_polygons(anchors_p, spec), maps["ekf"].features),
            ("P with flat-ground poses (level vehicle)", maps["flat"].classes, None),
            ("P with IMU-only pitch", maps["imu"].classes, None)], ms, xlim),
        "shared_map.png": plot_class_maps([
            ("P's own map (vertical EKF, C-SAM)", maps["ekf"].classes, None),
            (f"Q's sub-grids in P's frame through the joint C-SAM alignment and re-solved anchors "
             f"(alignment error {e1[2]:+.2f} deg); agreement with P {agreement:.3f}",
             shared.classes, subgrid_polygons(anchors_q, spec)),
            (f"before the joint solve: Q's own anchors, alignment from the first rendezvous "
             f"(error {e0[2]:+.2f} deg); agreement {agreement0:.3f}",
             shared0.classes, subgrid_polygons(anchors_q0, spec))], ms, xlim),
        "z_layer.png": plot_height_map(maps["ekf"].z, ms, "Z layer (mean height, vertical-EKF poses)", xlim),
    }
