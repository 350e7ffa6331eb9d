"""Charts for the report, drawn only from numbers in results.json.

Each function takes plain numbers (lists, dicts) and returns a :class:`Chart`:
an SVG data URI (matplotlib's SVG backend with text kept as text, so charts are
sharp at any zoom and in print, and the report stays one self-contained file)
and an alt text naming the title and axis labels of every panel, read off the
figure itself. One colour map (:data:`CMAP`) serves every heatmap and one
palette (:func:`class_colours`) every class, across the whole report.
matplotlib is imported here only, with the non-interactive Agg backend.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass

import numpy as np

#: The one colour map of every heatmap (sequential, readable in grey print).
CMAP = "Blues"
#: The palette classes are drawn in, in the model's class order.
PALETTE = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3",
           "#8c8c8c", "#ccb974", "#64b5cd")
_FONT = 9


@dataclass(frozen=True)
class Chart:
    """One chart: ``src`` an SVG data URI, ``alt`` its title and axis labels in words."""

    src: str
    alt: str


def class_colours(classes: list[str]) -> dict[str, str]:
    """The colour of each class, by its position in the model's class list."""
    return {c: PALETTE[k % len(PALETTE)] for k, c in enumerate(classes)}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matplotlib.rcParams.update({
        "svg.fonttype": "none",  # text stays text: selectable, sharp, searchable
        "svg.hashsalt": "waste-audit",  # ids from content, not from the clock: reproducible
        "font.size": _FONT, "axes.titlesize": _FONT + 1, "axes.labelsize": _FONT,
        "xtick.labelsize": _FONT - 1, "ytick.labelsize": _FONT - 1, "legend.fontsize": _FONT - 1,
    })
    return plt


def _alt(fig) -> Chart:
    parts = []
    for ax in fig.axes:
        if ax.get_label() == "<colorbar>":
            continue
        words = [w for w in (ax.get_title(), f"x axis: {ax.get_xlabel()}" if ax.get_xlabel()
                             else "", f"y axis: {ax.get_ylabel()}" if ax.get_ylabel() else "")
                 if w]
        if words:
            parts.append("; ".join(words))
    return " | ".join(parts)


def _percent(ax, *axes: str) -> None:
    """Shares (0-1) shown as percent on the given axes, as every table shows them."""
    from matplotlib.ticker import PercentFormatter

    for name in axes or ("y",):
        getattr(ax, f"{name}axis").set_major_formatter(PercentFormatter(1.0, decimals=0))


def _chart(fig) -> Chart:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", bbox_inches="tight", metadata={"Date": None})
    alt = _alt(fig)
    plt.close(fig)
    return Chart("data:image/svg+xml;base64," + base64.b64encode(buf.getvalue()).decode("ascii"),
                 alt)


def _text_colour(rgba) -> Chart:
    """Black or white, whichever reads on a cell of colour ``rgba`` (relative luminance)."""
    lin = [c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4 for c in rgba[:3]]
    return "black" if 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2] > 0.4 else "white"


def heatmap(matrix, row_labels, col_labels, title: str, fmt: str = "{:.2f}",
            cmap: str = CMAP, vmin=None, vmax=None, xlabel: str | None = None,
            ylabel: str | None = None) -> Chart:
    """Annotated heatmap; None cells are blank; cell text coloured from the cell's
    luminance."""
    plt = _plt()
    m = np.array([[np.nan if v is None else v for v in row] for row in matrix], float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(col_labels), 0.8 + 0.5 * len(row_labels)))
    im = ax.imshow(m, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
    ax.set_xticks(range(len(col_labels)), col_labels, rotation=40, ha="right")
    ax.set_yticks(range(len(row_labels)), row_labels)
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if np.isfinite(m[i, j]):
                ax.text(j, i, fmt.format(m[i, j]), ha="center", va="center", fontsize=_FONT - 1,
                        color=_text_colour(im.cmap(im.norm(m[i, j]))))
    ax.set_title(title)
    bar = fig.colorbar(im, ax=ax, fraction=0.04)
    if "%" in fmt:
        _percent(bar.ax)
    return _chart(fig)


def confusion(cm: dict, normalised: bool) -> Chart:
    """Confusion matrix heatmap: rows are true classes, columns predicted."""
    labels = cm["labels"]
    if normalised:
        return heatmap(cm["row_normalised"], labels, labels,
                       "Confusion matrix (row-normalised: recall on the diagonal)",
                       fmt="{:.0%}", vmin=0, vmax=1, xlabel="predicted class",
                       ylabel="true class")
    return heatmap(cm["counts"], labels, labels, "Confusion matrix (counts)", fmt="{:.0f}",
                   xlabel="predicted class", ylabel="true class")


def per_class_bars(per_class: dict, metric: str = "recall", floor: float | None = None,
                   ylabel: str | None = None) -> Chart:
    """Bars of a per-class metric with its bootstrap interval, and the gate's floor."""
    return metric_bars(per_class, metric, f"Per-class {metric}", floor=floor,
                       ylabel=ylabel or metric.replace("_", " ") + " (%)",
                       colours=class_colours(list(per_class)))


def metric_bars(records: dict, metric: str, title: str, *, floor: float | None = None,
                ylabel: str | None = None, colours: dict[str, str] | None = None,
                xlabel: str | None = None) -> Chart:
    """Bars of ``records[name][metric]`` with its ``<metric>_ci`` interval where every bar
    has one; a record whose metric is None is marked "too small" (no bar, not 0).
    ``floor`` draws the gate's limit as a line, and bars under it are hatched."""
    plt = _plt()
    names = list(records)
    vals = [records[c][metric] for c in names]
    fig, ax = plt.subplots(figsize=(6.0, 2.8))
    colour = [(colours or {}).get(c, PALETTE[0]) for c in names]
    bars_ = ax.bar(names, [v or 0.0 for v in vals], color=colour)
    for k, v in enumerate(vals):
        if v is None:
            ax.text(k, 0.02, "too small", ha="center", va="bottom", fontsize=_FONT - 1,
                    rotation=90)
        elif floor is not None and v < floor:
            bars_[k].set_hatch("//")
            bars_[k].set_edgecolor("black")
    cis = [records[c].get(f"{metric}_ci") for c, v in zip(names, vals) if v is not None]
    scored = [(c, v) for c, v in zip(names, vals) if v is not None]
    if cis and all(ci and None not in ci[:2] for ci in cis):
        # An interval drawn around its point estimate; never negative lengths.
        lo = [max(v - ci[0], 0.0) for (_, v), ci in zip(scored, cis)]
        hi = [max(ci[1] - v, 0.0) for (_, v), ci in zip(scored, cis)]
        ax.errorbar([c for c, _ in scored], [v for _, v in scored], yerr=[lo, hi], fmt="none",
                    ecolor="black", capsize=3)
    if floor is not None:
        ax.axhline(floor, color="#b00", ls="--", lw=1.2, label=f"gate floor {floor:.0%}")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_ylim(0, 1.05)
    _percent(ax)
    ax.set_ylabel(ylabel or metric.replace("_", " ") + " (%)")
    ax.set_xlabel(xlabel or "class")
    ax.set_title(f"{title} (whiskers: 95 % bootstrap interval)")
    return _chart(fig)


def severity_curves(robustness: dict, floor: float | None = None) -> Chart:
    """Accuracy against severity: one panel per corruption with the overall accuracy,
    the worst class at each severity (dotted) and the clean accuracy (dashed)."""
    plt = _plt()
    sev = robustness["severities"]
    names = robustness["corruption_names"]
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols + 1.8, 2.3 * rows + 0.5),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, names):
        entry = robustness[name]
        ax.plot(sev, [entry[f"severity_{s}"]["accuracy"] for s in sev], marker="o",
                color=PALETTE[0], label="all items")
        worst = [min((v for v in (entry[f"severity_{s}"].get("per_class_accuracy") or {})
                      .values() if v is not None), default=np.nan) for s in sev]
        ax.plot(sev, worst, marker=".", ls=":", color=PALETTE[3], label="worst class")
        ax.axhline(robustness["clean_accuracy"], color="grey", ls="--", lw=1, label="clean")
        if floor is not None:
            ax.axhline(floor, color="#b00", lw=0.8, label=f"gate {floor:.0%}")
        ax.set_title(name.replace("_", " "))
        ax.set_ylim(0, 1.02)
        _percent(ax)
        ax.set_xticks(sev)
    for ax in axes[-1]:
        ax.set_xlabel("severity (1-5)")
    for ax in axes[:, 0]:
        ax.set_ylabel("accuracy (%)")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper")
    fig.suptitle("Accuracy under corruption, by severity", fontsize=_FONT + 1)
    return _chart(fig)


def prediction_shares(robustness: dict, classes: list[str], true_share: dict[str, float]
                      ) -> Chart:
    """What the model predicts under each corruption: per severity, the share of items
    predicted as each class (stacked); a bar taken over by one class is a collapse."""
    plt = _plt()
    names = robustness["corruption_names"]
    sev = robustness["severities"]
    colours = class_colours(classes)
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols + 1.8, 2.4 * rows + 0.5),
                             sharey=True, squeeze=False, layout="constrained")
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    labels = ["true"] + [str(s) for s in sev]
    for ax, name in zip(axes.flat, names):
        bottom = np.zeros(len(labels))
        for c in classes:
            shares = [true_share.get(c, 0.0)] + [
                (robustness[name][f"severity_{s}"].get("predicted_share") or {}).get(c, 0.0)
                for s in sev]
            ax.bar(labels, shares, bottom=bottom, color=colours[c], label=c, width=0.8)
            bottom += np.array(shares)
        ax.set_title(name.replace("_", " "))
        ax.set_ylim(0, 1.0)
        _percent(ax)
        ax.tick_params(axis="x", labelsize=_FONT - 2)
    for ax in axes[-1]:
        ax.set_xlabel("true mix, then severity")
    for ax in axes[:, 0]:
        ax.set_ylabel("items predicted (%)")
    handles, names_ = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names_, loc="outside right upper", title="predicted class")
    fig.suptitle("Predicted-class mix under each corruption (collapse: one colour takes over)",
                 fontsize=_FONT + 1)
    return _chart(fig)


def per_class_sim(per_class: dict, classes: list[str]) -> Chart:
    """Energy per pick (J) and cycle time (s) of the arm, by true class."""
    plt = _plt()
    names = [c for c in classes if c in per_class] + [c for c in per_class if c not in classes]
    colours = class_colours(classes)
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 2.8))
    for ax, key, label, title in (
            (axes[0], "energy_per_pick_j", "energy per pick (J)", "Mechanical energy per pick"),
            (axes[1], "cycle_time_s", "cycle time (s)", "Cycle time per pick")):
        vals = [per_class[c].get(key) for c in names]
        ax.bar(names, [v or 0.0 for v in vals], color=[colours.get(c, PALETTE[7]) for c in names])
        for k, v in enumerate(vals):
            if v is None:
                ax.text(k, 0, "n/a", ha="center", va="bottom", fontsize=_FONT - 1)
        ax.set_ylabel(label)
        ax.set_xlabel("true class")
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    return _chart(fig)


def class_corruption_heatmap(robustness: dict, classes: list[str]) -> Chart:
    """Mean accuracy over severities for each (class, corruption)."""
    names = robustness["corruption_names"]
    matrix = [[robustness[n]["per_class_mean_accuracy"].get(c) for n in names] for c in classes]
    return heatmap(matrix, classes, [n.replace("_", " ") for n in names],
                   "Accuracy per class and corruption (mean over "
                   "severities)", fmt="{:.0%}", vmin=0, vmax=1, xlabel="corruption",
                   ylabel="true class")


def reliability(before: list[dict], after: list[dict]) -> Chart:
    """Reliability diagrams before and after temperature scaling."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(7, 3), sharey=True)
    for ax, bins, title in ((axes[0], before, "before"), (axes[1], after, "after scaling")):
        centers = [(b["lo"] + b["hi"]) / 2 for b in bins]
        acc = [b["accuracy"] if b["accuracy"] is not None else 0 for b in bins]
        width = bins[0]["hi"] - bins[0]["lo"]
        ax.bar(centers, acc, width=width, edgecolor="black", color="#55a868", label="accuracy")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect")
        ax.set_xlabel("confidence (%)")
        ax.set_title(f"Reliability ({title})")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        _percent(ax, "x", "y")
    axes[0].set_ylabel("accuracy (%)")
    axes[0].legend(loc="upper left", fontsize=_FONT - 2)
    return _chart(fig)


def risk_coverage(curve: dict, threshold_coverage: float | None) -> Chart:
    """Error rate of accepted items against the share accepted."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3))
    ax.plot(curve["coverage"], curve["risk"], color="#c44e52")
    if threshold_coverage is not None:
        ax.axvline(threshold_coverage, color="grey", ls="--", label="review threshold")
        ax.legend()
    _percent(ax, "x", "y")
    ax.set_xlabel("coverage (% not sent to review)")
    ax.set_ylabel("risk (error rate, %)")
    ax.set_title("Risk-coverage")
    return _chart(fig)


def top_view(bins: dict, paths: list[list[list[float]]], pick: list[float]) -> Chart:
    """Top view of the cell: bins as squares, subsampled TCP paths as lines (metres)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for path in paths:
        p = np.array(path)
        if len(p):
            ax.plot(p[:, 0], p[:, 1], color="#4c72b0", alpha=0.25, lw=0.8)
    for name, xy in bins.items():
        ax.scatter([xy[0]], [xy[1]], marker="s", s=120, label=name)
    ax.scatter([pick[0]], [pick[1]], marker="*", s=160, color="black", label="pick point")
    ax.scatter([0], [0], marker="o", s=80, color="grey", label="arm base")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best")
    ax.set_title("Cell top view and TCP paths")
    return _chart(fig)


def trend(dates: list[str], series: dict[str, list[float | None]]) -> Chart:
    """Lines of archive metrics over audits, on a time axis (UTC), one marker per audit;
    audits on the same day are told apart by their number."""
    from datetime import datetime

    import matplotlib.dates as mdates

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 3.0))
    when = [datetime.fromisoformat(d.replace("Z", "+00:00")) for d in dates]
    distinct = len({w.date() for w in when}) > 1 and len(set(when)) == len(when)
    x = when if distinct else list(range(1, len(dates) + 1))
    for name, values in series.items():
        ax.plot(x, [np.nan if v is None else v for v in values], marker="o", label=name)
    if distinct:
        locator = mdates.AutoDateLocator(maxticks=8)
        ax.xaxis.set_major_locator(locator)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))
        ax.set_xlabel("audit date (UTC)")
    else:  # all on one day (or at one time): number them, the table gives the times
        ax.set_xticks(x)
        first = when[0].strftime("%Y-%m-%d") if when else ""
        ax.set_xlabel(f"archived audit number (all on {first} UTC; times in the table)"
                      if when and len({w.date() for w in when}) == 1 else "archived audit number")
    ax.set_ylabel("share (ECE: lower is better)")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Trend over archived audits")
    return _chart(fig)
