"""Figures of the analysis (matplotlib, Agg backend, nothing displayed): each returns the figure and saves it
when given a path.

- :func:`plot_contexts`: context embeddings (one panel per embedding, e.g. PCA and t-SNE) coloured by a physics
  parameter, one marker per regime (the paper's Figure 5).
- :func:`plot_error_vs_parameter`: binned error against a parameter per method / regime, training range shaded
  (Figure 4b); :func:`plot_error_grid`: the same in a grid of panels (a row per horizon, a column per parameter).
- :func:`plot_rollout`: true against imagined trajectory, one panel per state dimension (Figure 6).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

MARKERS = ("o", "^", "s", "D", "v", "P", "X")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, path: str | None, dpi: int = 110):
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig


def plot_contexts(panels: Mapping[str, torch.Tensor], color, *, regime_index: torch.Tensor | None = None,
                  regimes: Sequence[str] = (), color_label="", title: str = "", equal_aspect: bool = False,
                  path: str | None = None):
    """Scatter each 2-d embedding of ``panels`` (``{title: [N, 2]}``) coloured by a physics parameter.

    Args:
        panels: panel title -> ``[N, 2]`` points (rows in the same order as the colours).
        color: ``[N]`` the parameter that colours every panel, or ``{panel title: [N]}`` one per panel.
        regime_index: ``[N]`` index into ``regimes`` (one marker per regime); ``None``: one marker.
        regimes: regime names for the legend.
        color_label: colour-bar label (e.g. ``"mass"``), or ``{panel title: label}``.
        title: figure title.
        equal_aspect: one data unit is as long on both axes (for PCA, where a small second component should look
            small); off for embeddings whose axes have no scale (t-SNE), which then fill the panel.
        path: save here (PNG) when given.

    Example:
        >>> fig = plot_contexts({"PCA": torch.randn(20, 2)}, torch.rand(20), color_label="mass")
        >>> len(fig.axes)  # the panel and its colour bar
        2
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.0), squeeze=False)
    groups = [None] if regime_index is None else sorted(set(regime_index.tolist()))
    for ax, (name, pts) in zip(axes[0], panels.items()):
        pts = pts.detach().float().numpy()
        c = (color[name] if isinstance(color, Mapping) else color).detach().reshape(-1).float().numpy()
        lo, hi = float(c.min()), float(c.max())
        sc = None
        for gi, g in enumerate(groups):
            rows = slice(None) if g is None else (regime_index == g).numpy()
            label = regimes[g] if g is not None and g < len(regimes) else None
            sc = ax.scatter(pts[rows, 0], pts[rows, 1], c=c[rows], cmap="viridis", vmin=lo, vmax=hi, s=9,
                            alpha=0.75, marker=MARKERS[gi % len(MARKERS)], label=label, linewidths=0)  # fmt: skip
        ax.set_title(name)
        if equal_aspect:
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_xticks([])
        ax.set_yticks([])
        if regime_index is not None and regimes:
            from matplotlib.lines import Line2D

            handles = [Line2D([], [], ls="", marker=MARKERS[gi % len(MARKERS)], color="0.35", label=regimes[g])
                       for gi, g in enumerate(groups) if g < len(regimes)]  # fmt: skip
            ax.legend(handles=handles, fontsize=7, loc="best")
        fig.colorbar(sc, ax=ax, label=color_label[name] if isinstance(color_label, Mapping) else color_label)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_error_vs_parameter(curves: Mapping[str, Mapping], *, parameter: str = "mass",
                            train_range: tuple[float, float] | None = None, ylabel: str = "one-step MSE (raw units)",
                            title: str = "", log_y: bool = True, path: str | None = None):
    """Binned error against a parameter, one line per curve (e.g. method or regime), training range shaded; error
    bars one std (on a log axis the lower bar stops at a tenth of the mean).

    Args:
        curves: label -> the output of :func:`~torchrl_cadm.analysis.prediction.bin_errors`
            (``center``, ``mean``, ``std``, ``count``).
        parameter: x-axis label.
        train_range: ``(low, high)`` of the training parameter set, shaded.
        ylabel, title: labels.
        log_y: logarithmic error axis.
        path: save here when given.

    Example:
        >>> b = {"center": [0.5, 1.0, 1.5], "mean": [0.3, 0.1, 0.4], "std": [0.1, 0.0, 0.1], "count": [2, 2, 2]}
        >>> fig = plot_error_vs_parameter({"CaDM": b}, train_range=(0.75, 1.25))
        >>> fig.axes[0].get_xlabel()
        'mass'
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.9))
    _draw_errors(ax, curves, train_range, log_y)
    ax.set_xlabel(parameter)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    return _finish(fig, path)


def _draw_errors(ax, curves: Mapping[str, Mapping], train_range, log_y: bool) -> None:
    """One error-bar line per curve (colour and marker by position in ``curves``) over the shaded training range
    (``(low, high)`` or a list of them)."""
    spans = [] if train_range is None else [train_range]
    if spans and isinstance(train_range[0], (list, tuple)):  # several spans
        spans = list(train_range)
    for j, span in enumerate(spans):
        ax.axvspan(*span, color="tab:pink", alpha=0.25, label="training range" if j == 0 else None)
    for i, (label, b) in enumerate(curves.items()):
        if not b["center"]:
            continue
        low = [min(s, 0.9 * m) for s, m in zip(b["std"], b["mean"])] if log_y else b["std"]  # stays above 0
        ax.errorbar(b["center"], b["mean"], yerr=[low, b["std"]], marker=MARKERS[i % len(MARKERS)], capsize=2, ms=4,
                    color=f"C{i % 10}", label=label)  # fmt: skip
    if log_y:
        ax.set_yscale("log")


def plot_error_grid(grid: Mapping[str, Mapping[str, Mapping[str, Mapping]]], *,
                    train_ranges: Mapping[str, tuple | list | None] | None = None,
                    tick_labels: Mapping[str, Mapping[float, str]] | None = None, ylabel: str = "MSE (raw units)",
                    title: str = "", log_y: bool = True, path: str | None = None):
    """Binned errors in a grid: one row per entry of ``grid`` (e.g. a horizon), one column per parameter, one line per
    curve (e.g. method, same colour in every panel), the training range shaded in each panel.

    Args:
        grid: ``{row label: {parameter: {curve label: bin_errors output}}}``; every row has the same parameters.
        train_ranges: ``{parameter: (low, high)}`` or a list of such spans per parameter, shaded.
        tick_labels: ``{parameter: {x: label}}`` for a categorical axis (e.g. which actuator is crippled).
        ylabel: the y label of every row (prefixed with the row label).
        title: figure title.
        log_y: logarithmic error axis.
        path: save here when given.

    Example:
        >>> b = {"center": [0.5, 1.0], "mean": [0.3, 0.1], "std": [0.1, 0.0], "count": [2, 2]}
        >>> fig = plot_error_grid({"k = 1": {"mass": {"A": b}, "damping": {"A": b}}, "k = 10": {"mass": {"A": b},
        ...                        "damping": {"A": b}}}, train_ranges={"mass": (0.75, 1.25)})
        >>> len(fig.axes), fig.axes[1].get_xlabel()
        (4, 'damping')
    """
    plt = _pyplot()
    rows = list(grid)
    params = list(grid[rows[0]]) if rows else []
    if not rows or not params:
        raise ValueError("plot_error_grid needs at least one row and one parameter")
    fig, axes = plt.subplots(len(rows), len(params), figsize=(max(4.6 * len(params), 6.4), 3.2 * len(rows)),
                             squeeze=False)  # fmt: skip
    for r, row in enumerate(rows):
        for c, param in enumerate(params):
            ax = axes[r][c]
            _draw_errors(ax, grid[row][param], (train_ranges or {}).get(param), log_y)
            ticks = (tick_labels or {}).get(param)
            if ticks:
                ax.set_xticks(list(ticks))
                ax.set_xticklabels(list(ticks.values()), fontsize=8)
            ax.set_xlabel(param)
            if c == 0:
                ax.set_ylabel(f"{row}: {ylabel}" if ylabel else row)
            if r == 0 and c == 0:
                ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_rollout(true: torch.Tensor, predicted: torch.Tensor, *, dim_names: Sequence[str] | None = None,
                 title: str = "", max_dims: int = 9, path: str | None = None):
    """True against imagined states per state dimension.

    Args:
        true: ``[H + 1, D]`` real states.
        predicted: ``[E, H + 1, D]`` per-member imagined states (``[H + 1, D]`` for one): thin lines per member,
            a thick dashed line for the member mean.
        dim_names: panel titles (default ``s[i]``).
        title: figure title.
        max_dims: plot at most the first ``max_dims`` dimensions.
        path: save here when given.

    Example:
        >>> fig = plot_rollout(torch.zeros(6, 3), torch.zeros(2, 6, 3))
        >>> len(fig.axes)
        3
    """
    plt = _pyplot()
    if predicted.dim() == 2:
        predicted = predicted.unsqueeze(0)
    dims = min(true.shape[-1], max_dims)
    cols = min(dims, 3)
    rows = -(-dims // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.5 * rows), squeeze=False)
    steps = torch.arange(true.shape[0]).numpy()
    for d in range(rows * cols):
        ax = axes[d // cols][d % cols]
        if d >= dims:
            ax.set_visible(False)
            continue
        ax.plot(steps, true[:, d].numpy(), color="black", lw=1.6, label="true")
        if predicted.shape[0] > 1:
            for e in range(predicted.shape[0]):
                ax.plot(steps, predicted[e, :, d].numpy(), color="tab:orange", lw=0.6, alpha=0.5)
        ax.plot(steps, predicted.mean(0)[:, d].numpy(), color="tab:orange", lw=1.6, ls="--", label="model")
        ax.set_title(dim_names[d] if dim_names is not None else f"s[{d}]", fontsize=9)
        if d == 0:
            ax.legend(fontsize=7)
        if d // cols == rows - 1:
            ax.set_xlabel("step")
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def close(fig) -> None:
    """Release a figure returned by the functions above."""
    _pyplot().close(fig)


__all__ = ["close", "plot_contexts", "plot_error_grid", "plot_error_vs_parameter", "plot_rollout"]
