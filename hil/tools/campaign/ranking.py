"""A gain search's result (hil.tools.campaign.search): its candidates ranked by the objective over the same
plants, the winner written as a gain set (``DIR/gain_set.yaml``, ready for controller.gain_sets) and the
picture (``DIR/search.png``: the objective per candidate, a heat map over two gains).

A candidate's figures come from the campaign's table alone (``results.parquet`` and the search in its
``campaign.json``): the ranking of a table is the same whoever ran it.
"""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.tools.campaign.report import BAND_MM, ERROR, error_figures, rows_by_label
from hil.tools.campaign.search import Objective

__all__ = ["gain_set_yaml", "ranking_text", "search_ranking", "search_result"]


def search_ranking(columns: dict[str, list], search: dict[str, Any], band_mm: float = BAND_MM) -> dict[str, Any]:
    """The candidates of ``search`` (a campaign.json's) ranked by its objective over the rows of ``columns``
    (best first; ties by the candidate's number, the base set 0), the winner and its gain set."""
    objective = Objective(**search["objective"])
    law, base = search["law"], search["base_set"][search["law"]]
    by_label = rows_by_label(columns["label"], search["labels"])
    entries = []
    for number, (label, overrides) in enumerate(zip(search["labels"], search["candidates"])):
        rows = by_label[label]
        cost = np.array([columns[objective.metric][i] for i in rows], dtype=float)
        entries.append({"label": label, "candidate": number, "plants": len(rows),
                        "gains": {g: overrides.get(g, base[g]) for g in search["grid"]},
                        "objective": objective.figure(cost), "_key": (objective.key(cost), number),
                        **error_figures(np.array([columns[ERROR][i] for i in rows], dtype=float), band_mm)})
    entries.sort(key=lambda e: e.pop("_key"))
    for rank, entry in enumerate(entries, 1):
        entry["rank"] = rank
    winner = entries[0]
    gain_set = copy.deepcopy(search["base_set"])
    gain_set[law].update(search["candidates"][winner["candidate"]])
    return {"law": law, "base": next(e for e in entries if e["candidate"] == 0), "winner": winner,
            "objective": objective.text(), "higher_is_better": objective.inside is not None, "band_mm": band_mm,
            "name": search["name"], "gain_set": gain_set, "ranking": entries}


def search_result(out: Path, band_mm: float = BAND_MM) -> dict[str, Any] | None:
    """The ranking of the search campaign in ``out``, with the winner's gain set and the picture written there
    (None: the campaign has no search)."""
    import pyarrow.parquet as pq
    table = pq.read_table(out / "results.parquet")
    meta = json.loads(table.schema.metadata[b"campaign"])
    if "search" not in meta:
        return None
    result = search_ranking(table.to_pydict(), meta["search"], band_mm)
    (out / "gain_set.yaml").write_text(gain_set_yaml(result, meta))
    result["files"] = [str(out / "gain_set.yaml"), _picture(out / "search.png", result, meta)]
    return result


def gain_set_yaml(result: dict[str, Any], meta: dict[str, Any]) -> str:
    """The winner as a gain set of controller.gain_sets (every law's gains: the base set's but the searched law's),
    after comments saying the spec, the objective and the figures it won with."""
    import yaml
    search, winner, base = meta["search"], result["winner"], result["base"]
    inside = f"inside_{result['band_mm']:g}_mm_pct"
    changed = search["candidates"][winner["candidate"]]

    def figures(e: dict[str, Any]) -> str:
        err = e[ERROR]
        return (f"{e['objective']:.4g}; inside +-{result['band_mm']:g} mm {e[inside]:.1f} %, steady |e| p50 "
                f"{err['p50']:.3f}, p95 {err['p95']:.3f}, max {err['max']:.3f} mm")
    lines = [f"# The winner of the gain search {meta['name']} ({meta['spec']}, digest {meta['digest'][:12]}), ranked by",
             f"# {result['objective']} over {winner['plants']} plants (case {search['case']}, "
             f"{search['duration_s']:g} s), against the base set on the same plants:",
             f"#   {winner['label']}: {figures(winner)}",
             f"#   {base['label']} (the base set): {figures(base)}",
             f"# {result['law']}: the {search['gains']} set with " +
             (", ".join(f"{g} = {v:g}" for g, v in changed.items()) if changed else "no change (no candidate beat it)") +
             f"; the other laws: the {search['gains']} set's" +
             ("; adaptation (eq (7), eq (23)): as the candidates ran with it." if "adaptation" in result["gain_set"]
              else "."),
             "# Paste under controller.gain_sets of the daemon config; then e.g. `hil sim --gains "
             f"{search['name']}`."]
    return "\n".join(lines) + "\n" + yaml.safe_dump({search["name"]: result["gain_set"]}, sort_keys=False)


def ranking_text(result: dict[str, Any]) -> str:
    """The ranking as a table, the winner and the files."""
    band, gains = result["band_mm"], list(result["winner"]["gains"])
    inside = f"inside_{band:g}_mm_pct"
    lines = [f"gain search of {result['law']}: {len(result['ranking'])} candidates by {result['objective']}",
             f"  {'rank':>4} {'label':<18} " + " ".join(f"{g:>{max(9, len(g))}}" for g in gains) +
             f" {'objective':>10} {f'+-{band:g} mm':>9} {'p50 mm':>7} {'p95 mm':>7} {'max mm':>7}"]
    for e in result["ranking"]:
        err = e[ERROR]
        lines.append(f"  {e['rank']:>4} {e['label'] + (' (base)' if e['candidate'] == 0 else ''):<18} " +
                     " ".join(f"{e['gains'][g]:>{max(9, len(g))}.4g}" for g in gains) +
                     f" {e['objective']:>10.4g} {e[inside]:>7.1f} % {err['p50']:>7.3f} {err['p95']:>7.3f} "
                     f"{err['max']:>7.3f}")
    lines.append(f"  winner: {result['winner']['label']}, written as the gain set {result['name']}")
    lines += [f"  file: {f}" for f in result.get("files", [])]
    return "\n".join(lines)


def _picture(path: Path, result: dict[str, Any], meta: dict[str, Any]) -> str:
    """The objective per candidate in rank order (the base and the winner marked) and, over the first two gains of
    the grid with several values, a heat map of the objective with the other gains at the winner's values."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ranking, winner = result["ranking"], result["winner"]
    two = [g for g, values in meta["search"]["grid"].items() if len(values) > 1][:2]
    fig, axes = plt.subplots(1, 2 if len(two) == 2 else 1, figsize=(12 if len(two) == 2 else 7, 4.5),
                             constrained_layout=True, squeeze=False)
    ax = axes[0][0]
    colours = ["tab:red" if e["candidate"] == 0 else "tab:green" if e is winner else "tab:blue" for e in ranking]
    ax.bar(range(len(ranking)), [e["objective"] for e in ranking], color=colours)
    ax.set_xticks(range(len(ranking)), [e["label"].rpartition("#")[2] if e["candidate"] else "base"
                                        for e in ranking], fontsize=7, rotation=90)
    ax.set_xlabel("candidate (#N of the search; green: the winner, red: the base set)")
    ax.set_ylabel(result["objective"], fontsize=8)
    ax.set_title(f"{meta['name']}: {len(ranking)} candidates over {winner['plants']} plants", fontsize=10)
    if len(two) == 2:
        _heat_map(axes[0][1], result, two, meta["search"]["grid"])
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _heat_map(ax: Any, result: dict[str, Any], two: list[str], grid: dict[str, list[float]]) -> None:
    """The objective over gains ``two`` (x, y), the other gains of the grid at the best grid point's values (the
    winner's, unless the base set off the grid won)."""
    xs, ys = sorted(grid[two[0]]), sorted(grid[two[1]])
    best = next(e for e in result["ranking"] if all(v in grid[g] for g, v in e["gains"].items()))
    others = {g: v for g, v in best["gains"].items() if g not in two}
    cells = np.full((len(ys), len(xs)), math.nan)
    for e in result["ranking"]:
        g = e["gains"]
        if all(g[k] == v for k, v in others.items()) and g[two[0]] in xs and g[two[1]] in ys:
            cells[ys.index(g[two[1]]), xs.index(g[two[0]])] = e["objective"]
    from matplotlib.patches import Rectangle
    image = ax.imshow(cells, origin="lower", aspect="auto", cmap="viridis" if result["higher_is_better"] else "viridis_r")
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
    for (r, c), value in np.ndenumerate(cells):
        if math.isfinite(value):
            ax.text(c, r, f"{value:.3g}", ha="center", va="center", fontsize=8,
                    bbox={"facecolor": "w", "alpha": 0.7, "linewidth": 0})
    ax.add_patch(Rectangle((xs.index(best["gains"][two[0]]) - 0.5, ys.index(best["gains"][two[1]]) - 0.5), 1, 1,
                           fill=False, edgecolor="tab:red", linewidth=2.5))
    ax.set_xlabel(two[0])
    ax.set_ylabel(two[1])
    fixed = ", ".join(f"{g} = {v:g}" for g, v in others.items())
    ax.set_title(result["objective"] + (f"\n({fixed}: the best grid point's)" if fixed else ""), fontsize=8)
    ax.figure.colorbar(image, ax=ax)
