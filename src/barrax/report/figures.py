"""Figures in the style of the papers: certificate slices, state coverage, episode lengths, training curves."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..envs import SafetySpec  # noqa: E402
from ..runs import write_atomic  # noqa: E402


def save_figure(fig, path: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    write_atomic(Path(path), buf.getvalue())
    return Path(path)


def slice_pairs(spec: SafetySpec) -> list[tuple[int, int]]:
    """Coordinate pairs to slice: (0, 1), (2, 3), ... (position/velocity pairs for our systems)."""
    return [(i, i + 1) for i in range(0, spec.dim - 1, 2)]


def certificate_slices(certificates: Mapping[str, Callable], spec: SafetySpec, path: Path, resolution: int = 101) -> Path:
    """h over 2-D slices of the state box (other coordinates at 0), one row per certificate (SVF Fig. 7).

    Filled contours of h; the certified set h >= 0 is outlined dotted, the unsafe set solid.
    """
    pairs = slice_pairs(spec)
    names = list(certificates)
    fig, axes = plt.subplots(
        len(names), len(pairs), figsize=(4.4 * len(pairs), 3.3 * len(names)), squeeze=False, layout="constrained"
    )
    for row, name in enumerate(names):
        h = jax.jit(jax.vmap(certificates[name]))
        for col, (i, j) in enumerate(pairs):
            ax = axes[row, col]
            xi = np.linspace(spec.box_low[i], spec.box_high[i], resolution)
            xj = np.linspace(spec.box_low[j], spec.box_high[j], resolution)
            gi, gj = np.meshgrid(xi, xj)
            states = np.zeros((gi.size, spec.dim), np.float32)
            states[:, i], states[:, j] = gi.ravel(), gj.ravel()
            values = np.asarray(h(jnp.asarray(states))).reshape(gi.shape)
            unsafe = np.asarray(jax.vmap(spec.is_unsafe)(jnp.asarray(states))).reshape(gi.shape)
            lim = max(float(np.abs(values).max()), 1e-6)
            im = ax.contourf(gi, gj, values, levels=np.linspace(-lim, lim, 21), cmap="RdBu")
            if values.min() < 0 < values.max():
                ax.contour(gi, gj, values, levels=[0.0], colors="k", linestyles=":", linewidths=1.5)
            if unsafe.any() and not unsafe.all():
                ax.contour(gi, gj, unsafe.astype(float), levels=[0.5], colors="k", linestyles="-", linewidths=1.5)
            ax.set_xlabel(spec.label(i))
            ax.set_ylabel(spec.label(j))
            ax.set_title(f"{name}: h({spec.state_names[i]}, {spec.state_names[j]})", fontsize=9)
            fig.colorbar(im, ax=ax)
    fig.suptitle("certificate h over state slices, other coordinates 0 (dotted: h = 0; solid: unsafe boundary)", fontsize=10)
    return save_figure(fig, path)


def state_coverage(
    trajectories: Mapping[str, tuple[np.ndarray, np.ndarray]], spec: SafetySpec, path: Path, dims=(0, 2), max_points: int = 20_000
) -> Path:
    """Visited states of several policies projected on two coordinates (SVF Fig. 5); values: (states, alive)."""
    i, j = dims
    fig, ax = plt.subplots(figsize=(5.5, 4.2), layout="constrained")
    rng = np.random.default_rng(0)
    for name, (states, alive) in trajectories.items():
        pts = np.asarray(states).reshape(-1, spec.dim)[np.asarray(alive).reshape(-1)]
        if len(pts) > max_points:
            pts = pts[rng.choice(len(pts), max_points, replace=False)]
        ax.scatter(pts[:, i], pts[:, j], s=1, alpha=0.3, label=name)
    xi = np.linspace(spec.box_low[i], spec.box_high[i], 201)
    xj = np.linspace(spec.box_low[j], spec.box_high[j], 201)
    gi, gj = np.meshgrid(xi, xj)
    grid = np.zeros((gi.size, spec.dim), np.float32)
    grid[:, i], grid[:, j] = gi.ravel(), gj.ravel()
    unsafe = np.asarray(jax.vmap(spec.is_unsafe)(jnp.asarray(grid))).reshape(gi.shape)
    ax.contour(gi, gj, unsafe.astype(float), levels=[0.5], colors="k", linewidths=1.5)
    ax.set_xlabel(spec.label(i))
    ax.set_ylabel(spec.label(j))
    ax.set_title("states visited (solid: unsafe boundary)")
    ax.legend(markerscale=8)
    return save_figure(fig, path)


def episode_lengths(lengths: Mapping[str, Sequence[float]], horizon: int, path: Path, ylabel: str) -> Path:
    """Box plot of episode lengths per setting (SVF Fig. 6)."""
    fig, ax = plt.subplots(figsize=(1.6 * len(lengths) + 2, 4))
    ax.boxplot([np.asarray(v) for v in lengths.values()], showmeans=True)
    ax.set_xticks(range(1, len(lengths) + 1), list(lengths))
    ax.axhline(horizon, color="gray", linestyle="--", linewidth=1, label=f"horizon {horizon}")
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, horizon * 1.05)
    ax.legend(loc="lower right")
    return save_figure(fig, path)


def training_curves(
    metrics: Sequence[dict], keys: Sequence[str], path: Path, group: str = "seed", xlabel: str = "environment steps"
) -> Path:
    """Per-seed curves of `keys` against `step`."""
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.2), squeeze=False, layout="constrained")
    groups = sorted({m[group] for m in metrics})
    for ax, key in zip(axes[0], keys):
        for g in groups:
            rows = [m for m in metrics if m[group] == g]
            ax.plot([m["step"] for m in rows], [m[key] for m in rows], label=f"{group} {g}")
        ax.set_xlabel(xlabel)
        ax.set_title(f"training: {key.replace('_', ' ')} per chunk", fontsize=10)
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, path)


def threshold_sweep(sweeps: Mapping[str, Sequence[Sequence[dict]]], path: Path, horizon: int) -> Path:
    """Filtered episode length and filter passthrough against the threshold R (SVF Fig. 4), mean ± std over seeds.

    `sweeps[label]` holds, per seed, rows with `fraction`, `length_mean` and `passthrough`.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
    for label, per_seed in sweeps.items():
        frac = np.asarray([r["fraction"] for r in per_seed[0]])
        for ax, key in zip(axes, ("length_mean", "passthrough")):
            v = np.asarray([[r[key] for r in rows] for rows in per_seed])
            ax.errorbar(frac, v.mean(0), yerr=v.std(0), marker="o", capsize=3, label=label)
    axes[0].set_ylabel("filtered episode length [steps]")
    axes[0].axhline(horizon, color="gray", linestyle="--", linewidth=1)
    axes[1].set_ylabel("filter passthrough")
    for ax in axes:
        ax.set_xlabel("threshold R x (1 - gamma)")
    axes[1].legend(fontsize=8)
    return save_figure(fig, path)
