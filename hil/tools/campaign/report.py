"""`hil campaign report DIR`: what a control engineer asks of a campaign's table.

Per law entry: the share of plants inside a band, the percentiles of the steady error, the factor that hurts
most (ranked by Spearman's rank correlation of the steady error with each factor: a monotone effect, whatever
its shape; a factor of names by the correlation ratio of the error's ranks), the worst plants with the command
that reruns each one alone; as pictures, the distribution of the steady error per law entry and the error
against each factor.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["BAND_MM", "ERROR", "campaign_report", "error_figures", "report_text", "rows_by_label"]

BAND_MM = 0.5  # the paper's claim: the steady error of ARDSC within +-0.5 mm (sec. 4)
ERROR = "steady_abs_max_mm"


def campaign_report(out: Path, *, band_mm: float = BAND_MM, worst: int = 5) -> dict[str, Any]:
    """The figures of ``out/results.parquet`` per law (and, when matplotlib can draw, ``out/report_*.png``)."""
    import pyarrow.parquet as pq
    table = pq.read_table(out / "results.parquet")
    meta = json.loads(table.schema.metadata[b"campaign"])
    columns = table.to_pydict()
    factors = meta["factors"]
    labels = columns.get("label") or [f"{a}/{b}" for a, b in zip(columns["law"], columns["gains"])]  # a table of
    # before law entries had labels (vccs-hil 03c423e and older) named each law/gains
    by_label = rows_by_label(labels, meta["laws"])
    laws: dict[str, Any] = {}
    for label, rows in by_label.items():
        err = np.array([columns[ERROR][i] for i in rows])
        ranking = [{"factor": name, **_association([columns[name][i] for i in rows], err)} for name in factors]
        ranking.sort(key=lambda r: -_strength(r))
        order = sorted(rows, key=lambda i: -columns[ERROR][i])[:worst]
        laws[label] = {
            "plants": len(rows),
            **error_figures(err, band_mm),
            "hurts_most": ranking[0]["factor"] if ranking and _strength(ranking[0]) > 0 else None,
            "ranking": ranking,
            "worst": [{"run": columns["run"][i], "plant": columns["plant"][i], ERROR: columns[ERROR][i],
                       "factors": {n: columns[n][i] for n in factors},
                       "rerun": f"hil campaign rerun {out} {columns['run'][i]}"} for i in order],
        }
    report = {"campaign": meta["name"], "runs": table.num_rows, "band_mm": band_mm, "laws": laws}
    report["pictures"] = _pictures(out, columns, by_label, meta, band_mm)
    return report


def rows_by_label(labels: list[str], wanted: list[str]) -> dict[str, list[int]]:
    """The row numbers of each of the ``wanted`` labels (of a law entry, a search's candidate), in one pass."""
    out: dict[str, list[int]] = {label: [] for label in wanted}
    for i, label in enumerate(labels):
        if label in out:
            out[label].append(i)
    return out


def error_figures(err: np.ndarray, band_mm: float) -> dict[str, Any]:
    """The share of plants whose steady error is inside +-``band_mm`` and the error's p50, p95 and max."""
    return {f"inside_{band_mm:g}_mm_pct": 100.0 * float(np.mean(err <= band_mm)) if len(err) else None,
            ERROR: {"p50": _pct(err, 50), "p95": _pct(err, 95), "max": _pct(err, 100)}}


def _association(values: list[Any], err: np.ndarray) -> dict[str, float]:
    """How closely the steady error follows a factor, from ranks (a monotone effect, whatever its shape):
    Spearman's rho for a number; for a name (the trajectory) the correlation ratio of the error's ranks among the
    names' groups, eta = sqrt(H / (n - 1)) with Kruskal-Wallis' H (ties corrected), which is |rho| for two names."""
    from scipy.stats import kruskal, spearmanr
    named = bool(values) and isinstance(values[0], str)
    if len(set(values)) < 2 or len(set(err.tolist())) < 2:
        return {"eta" if named else "spearman": math.nan}
    if named:
        groups = [err[[v == name for v in values]] for name in sorted(set(values))]
        return {"eta": math.sqrt(float(kruskal(*groups).statistic) / (len(err) - 1))}
    return {"spearman": float(spearmanr(values, err).statistic)}


def _strength(entry: dict[str, Any]) -> float:
    """An association's size for the ranking (0 where it has none)."""
    value = entry.get("spearman", entry.get("eta"))
    return abs(value) if math.isfinite(value) else 0.0


def _pct(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _pictures(out: Path, columns: dict[str, list], by_label: dict[str, list[int]], meta: dict[str, Any],
              band_mm: float) -> list[str]:
    """The steady error's distribution per law entry, and the error against each factor."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    factors = meta["factors"]
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    top = max(columns[ERROR]) if columns[ERROR] else 1.0
    bins = np.logspace(math.log10(max(1e-3, min(columns[ERROR]))), math.log10(max(top, 1e-2)), 40)
    for lab, rows in by_label.items():
        ax.hist([columns[ERROR][i] for i in rows], bins=bins, histtype="step", linewidth=1.5, label=lab)
    ax.axvline(band_mm, color="0.4", linestyle="--", label=f"+-{band_mm:g} mm")
    ax.set_xscale("log")
    ax.set_xlabel("steady |e| max [mm]")
    ax.set_ylabel("plants")
    ax.set_title(f"{meta['name']}: steady error over {meta['plants']} plants")
    ax.legend(fontsize=8)
    paths = [out / "report_distribution.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    if factors:
        n = len(factors)
        fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), sharey=True, constrained_layout=True, squeeze=False)
        for ax, name in zip(axes[0], factors):
            for lab, rows in by_label.items():
                ax.scatter([columns[name][i] for i in rows], [columns[ERROR][i] for i in rows], s=4, alpha=0.5,
                           label=lab)
            ax.set_yscale("log")
            ax.set_xlabel(name, fontsize=8)
        axes[0][0].set_ylabel("steady |e| max [mm]")
        axes[0][-1].legend(fontsize=7)
        paths.append(out / "report_factors.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return [str(p) for p in paths]


def report_text(report: dict[str, Any]) -> str:
    band = report["band_mm"]
    lines = [f"{report['campaign']}: {report['runs']} runs"]
    for label, law in report["laws"].items():
        e = law["steady_abs_max_mm"]
        top = law["ranking"][0] if law["hurts_most"] else {}
        hurts = f"; hurts most: {top['factor']} (rho {top['spearman']:+.2f})" if "spearman" in top else \
            f"; hurts most: {top['factor']} (eta {top['eta']:.2f})" if top else ""
        lines.append(f"  {label:<14} inside +-{band:g} mm: {law[f'inside_{band:g}_mm_pct']:5.1f} % of {law['plants']} "
                     f"plants; steady |e| p50 {e['p50']:.3f}, p95 {e['p95']:.3f}, max {e['max']:.3f} mm{hurts}")
        for w in law["worst"][:3]:
            lines.append(f"      worst: run {w['run']} ({w[ERROR]:.3f} mm): {w['rerun']}")
    lines += [f"  picture: {p}" for p in report["pictures"]]
    return "\n".join(lines)
