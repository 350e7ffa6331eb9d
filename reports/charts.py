"""Charts for the report, drawn only from numbers in results.json.

Each function takes plain numbers (lists, dicts) and returns a PNG data URI, so
the report stays one self-contained file. matplotlib is imported here only,
with the non-interactive Agg backend.
"""

from __future__ import annotations

import base64
import io

import numpy as np

_DPI = 80


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _data_uri(fig) -> str:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _text_colour(rgba) -> str:
    """Black or white, whichever reads on a cell of colour ``rgba`` (relative luminance)."""
    lin = [c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4 for c in rgba[:3]]
    return "black" if 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2] > 0.4 else "white"


def heatmap(matrix, row_labels, col_labels, title: str, fmt: str = "{:.2f}",
            cmap: str = "Blues", vmin=None, vmax=None, xlabel: str | None = None,
            ylabel: str | None = None) -> str:
    """Annotated heatmap; None cells are blank; cell text coloured from the cell's
    luminance."""
    plt = _plt()
    m = np.array([[np.nan if v is None else v for v in row] for row in matrix], float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(col_labels), 0.8 + 0.5 * len(row_labels)))
    im = ax.imshow(m, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
    ax.set_xticks(range(len(col_labels)), col_labels, rotation=40, ha="right", fontsize=8)
    ax.set_yticks(range(len(row_labels)), row_labels, fontsize=8)
    if xlabel:
        ax.set_xlabel(xlabel, fontsize=8)
    if ylabel:
        ax.set_ylabel(ylabel, fontsize=8)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if np.isfinite(m[i, j]):
                ax.text(j, i, fmt.format(m[i, j]), ha="center", va="center", fontsize=7,
                        color=_text_colour(im.cmap(im.norm(m[i, j]))))
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.04)
    return _data_uri(fig)


def confusion(cm: dict, normalised: bool) -> str:
    """Confusion matrix heatmap: rows are true classes, columns predicted."""
    labels = cm["labels"]
    if normalised:
        return heatmap(cm["row_normalised"], labels, labels,
                       "Confusion matrix (row-normalised: recall on the diagonal)",
                       vmin=0, vmax=1, xlabel="predicted class", ylabel="true class")
    return heatmap(cm["counts"], labels, labels, "Confusion matrix (counts)", fmt="{:.0f}",
                   xlabel="predicted class", ylabel="true class")


def per_class_bars(per_class: dict, metric: str = "recall") -> str:
    """Bars of a per-class metric with its bootstrap interval when present."""
    return metric_bars(per_class, metric, f"Per-class {metric}")


def metric_bars(records: dict, metric: str, title: str) -> str:
    """Bars of ``records[name][metric]`` with its ``<metric>_ci`` interval where every bar
    has one; a record whose metric is None is marked "too small" (no bar, not 0)."""
    plt = _plt()
    names = list(records)
    vals = [records[c][metric] for c in names]
    fig, ax = plt.subplots(figsize=(5.5, 2.6))
    ax.bar(names, [v or 0.0 for v in vals], color="#4c72b0")
    for k, v in enumerate(vals):
        if v is None:
            ax.text(k, 0.02, "too small", ha="center", va="bottom", fontsize=7, rotation=90)
    cis = [records[c].get(f"{metric}_ci") for c, v in zip(names, vals) if v is not None]
    scored = [(c, v) for c, v in zip(names, vals) if v is not None]
    if cis and all(ci and None not in ci[:2] for ci in cis):
        # An interval drawn around its point estimate; never negative lengths.
        lo = [max(v - ci[0], 0.0) for (_, v), ci in zip(scored, cis)]
        hi = [max(ci[1] - v, 0.0) for (_, v), ci in zip(scored, cis)]
        ax.errorbar([c for c, _ in scored], [v for _, v in scored], yerr=[lo, hi], fmt="none",
                    ecolor="black", capsize=3)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(metric.replace("_", " "))
    ax.set_title(f"{title} (bars: 95 % bootstrap interval)", fontsize=9)
    ax.tick_params(axis="x", labelsize=8)
    return _data_uri(fig)


def severity_curves(robustness: dict) -> str:
    """Accuracy against severity, one line per corruption, clean accuracy dashed."""
    plt = _plt()
    sev = robustness["severities"]
    fig, ax = plt.subplots(figsize=(5.5, 3))
    for name in robustness["corruption_names"]:
        entry = robustness[name]
        ax.plot(sev, [entry[f"severity_{s}"]["accuracy"] for s in sev], marker="o", label=name)
    ax.axhline(robustness["clean_accuracy"], color="grey", ls="--", label="clean")
    ax.set_xlabel("severity")
    ax.set_ylabel("accuracy")
    ax.set_ylim(0, 1.02)
    ax.set_xticks(sev)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Accuracy under corruption", fontsize=9)
    return _data_uri(fig)


def class_corruption_heatmap(robustness: dict, classes: list[str]) -> str:
    """Mean accuracy over severities for each (class, corruption)."""
    names = robustness["corruption_names"]
    matrix = [[robustness[n]["per_class_mean_accuracy"].get(c) for n in names] for c in classes]
    return heatmap(matrix, classes, names, "Accuracy per class and corruption (mean over "
                   "severities)", cmap="RdYlGn", vmin=0, vmax=1, xlabel="corruption",
                   ylabel="true class")


def reliability(before: list[dict], after: list[dict]) -> str:
    """Reliability diagrams before and after temperature scaling."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(7, 3), sharey=True)
    for ax, bins, title in ((axes[0], before, "before"), (axes[1], after, "after scaling")):
        centers = [(b["lo"] + b["hi"]) / 2 for b in bins]
        acc = [b["accuracy"] if b["accuracy"] is not None else 0 for b in bins]
        width = bins[0]["hi"] - bins[0]["lo"]
        ax.bar(centers, acc, width=width, edgecolor="black", color="#55a868", label="accuracy")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect")
        ax.set_xlabel("confidence")
        ax.set_title(f"Reliability ({title})", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("accuracy")
    axes[0].legend(fontsize=7)
    return _data_uri(fig)


def risk_coverage(curve: dict, threshold_coverage: float | None) -> str:
    """Error rate of accepted items against the share accepted."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3))
    ax.plot(curve["coverage"], curve["risk"], color="#c44e52")
    if threshold_coverage is not None:
        ax.axvline(threshold_coverage, color="grey", ls="--", label="review threshold")
        ax.legend(fontsize=7)
    ax.set_xlabel("coverage (share not sent to review)")
    ax.set_ylabel("risk (error rate)")
    ax.set_title("Risk-coverage", fontsize=9)
    return _data_uri(fig)


def bars(labels: list[str], values: list[float], title: str, ylabel: str) -> str:
    """Plain bar chart."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 2.6))
    ax.bar(labels, [v or 0 for v in values], color="#8172b2")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.tick_params(axis="x", labelsize=8)
    return _data_uri(fig)


def top_view(bins: dict, paths: list[list[list[float]]], pick: list[float]) -> str:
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
    ax.legend(fontsize=6, loc="best")
    ax.set_title("Cell top view and TCP paths", fontsize=9)
    return _data_uri(fig)


def trend(dates: list[str], series: dict[str, list[float | None]]) -> str:
    """Lines of archive metrics over audits."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 2.8))
    x = range(len(dates))
    for name, values in series.items():
        ax.plot(x, [np.nan if v is None else v for v in values], marker="o", label=name)
    # One tick per audit, numbered: audits minutes apart must not share a label.
    ax.set_xticks(list(x), [f"#{k + 1}  {d[:19].replace('T', ' ')}" for k, d in
                            enumerate(dates)], rotation=30, ha="right", fontsize=7)
    ax.set_xlabel("archived audit (UTC)", fontsize=8)
    ax.set_ylabel("fraction (ECE: lower is better)", fontsize=8)
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Trend over archived audits", fontsize=9)
    return _data_uri(fig)
