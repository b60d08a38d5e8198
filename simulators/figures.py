"""PNG figures in the spirit of the paper's Figs. 2-4 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .metrics import mean_std


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax, values, color, label, log=True):
    """Mean +- std over trials; on a log axis the lower edge is clipped to mean / 10."""
    mean, std = mean_std(values)
    k = np.arange(mean.size)
    lower = np.maximum(mean - std, mean / 10) if log else mean - std
    ax.plot(k, mean, color=color, lw=1, label=label)
    ax.fill_between(k, lower, mean + std, color=color, alpha=0.25, lw=0)


def _shade_attack(ax, attack_window: tuple[int, int]) -> None:
    """The attack window k_a..T-1 as a light red band."""
    ax.axvspan(*attack_window, color="tab:red", alpha=0.08)


def _save(plt, fig, path: Path) -> Path:
    """Lay out, write the PNG at ``path`` (90 dpi) and close the figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def detection_figure(
    path: Path,
    title: str,
    signal_label: str,
    y_nominal: np.ndarray,
    y_attacked: np.ndarray,
    g_s: tuple[np.ndarray, np.ndarray],
    tau_s: float,
    g_p: tuple[np.ndarray, np.ndarray],
    tau_p: float,
    attack_window: tuple[int, int],
    forecaster: str,
) -> Path:
    """Three rows (Figs. 2-3): the signal of trial 0, then mean +- std over trials of g_s and
    g_p against their thresholds, nominal (left) and under attack (right)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True, sharey="row")
    k = np.arange(y_nominal.size)
    for col, (y, name) in enumerate(((y_nominal, "nominal"), (y_attacked, "under attack"))):
        ax = axes[0, col]
        ax.plot(k, y_nominal, color="0.6", lw=1, label="true")
        if col == 1:
            ax.plot(k, y, color="tab:red", lw=1, label="received")
        ax.set_title(f"{signal_label}, {name}")
        ax.legend(loc="upper right", fontsize=7)
        for row, (stats, tau, label) in enumerate(
            ((g_s, tau_s, f"g_s ({forecaster})"), (g_p, tau_p, "g_p (model-based)")), start=1
        ):
            ax = axes[row, col]
            _band(ax, stats[col], "tab:blue" if row == 1 else "tab:green", label)
            ax.axhline(tau, color="k", ls="--", lw=1, label="threshold")
            ax.set_yscale("log")
            ax.legend(loc="upper right", fontsize=7)
    for ax in axes[:, 1]:
        _shade_attack(ax, attack_window)
    for ax in axes[-1]:
        ax.set_xlabel("k")
    fig.suptitle(title)
    return _save(plt, fig, path)


def mitigation_figure(
    path: Path,
    err_unprotected: np.ndarray,
    err_protected: np.ndarray,
    attack_window: tuple[int, int],
    forecaster: str,
) -> Path:
    """Fig. 4: mean +- std of the state reconstruction error, unprotected vs protected."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    _band(ax, err_unprotected, "tab:red", "unprotected observer")
    _band(ax, err_protected, "tab:blue", f"protected by the g_s ({forecaster}) estimate")
    _shade_attack(ax, attack_window)
    ax.set_xlabel("k")
    ax.set_ylabel("|x_hat[k] - x[k]|")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    return _save(plt, fig, path)


def adaptive_figure(
    path: Path,
    g_s_oblivious: np.ndarray,
    g_s_adaptive: np.ndarray,
    tau_s: float,
    deviations: dict[str, np.ndarray],
    attack_window: tuple[int, int],
    forecaster: str,
) -> Path:
    """g_s under the oblivious (Theorem 1) and adaptive (SPSA) attacks, and the deviations."""
    plt = _plt()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 3.5), gridspec_kw={"width_ratios": [3, 1]})
    _band(ax, g_s_oblivious, "tab:red", "oblivious (Theorem 1)")
    _band(ax, g_s_adaptive, "tab:blue", "adaptive (SPSA)")
    ax.axhline(tau_s, color="k", ls="--", lw=1, label="tau_s")
    _shade_attack(ax, attack_window)
    ax.set_yscale("log")
    ax.set_title(f"g_s ({forecaster})")
    ax.set_xlabel("k")
    ax.legend(fontsize=8)
    names = list(deviations)
    bx.bar(names, [float(np.mean(np.abs(deviations[n]))) for n in names], color=["r", "b"])
    bx.set_title("mean |w' eps_p[T]|")
    return _save(plt, fig, path)
