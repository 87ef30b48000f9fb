"""The paper's results table (``tab:model-safety``) from episodes.csv: density bins, means with bootstrap
intervals, ``summary.csv`` and ``summary.md``, and paired differences between two policies."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from marl_sa.core import airspace
from marl_sa.evaluation.results import COLUMNS
from marl_sa.evaluation.scn import natural_key

if TYPE_CHECKING:
    import pandas as pd


# The summary's metrics, in the paper's column order, with the labels of tab:model-safety.
SUMMARY_METRICS = (("nmacs", "NMACs"), ("speed_adherence", "Speed Adher."), ("los_time_s", "LoS Time (s)"))
ENVIRONMENT_LABELS = {"training": "Training", "a": "Case (a)", "b": "Case (b)", "c": "Case (c)", "": "Other"}
# Density bins of tab:model-safety: (upper bound inclusive, label); case c has fewer aircraft.
DENSITY_BINS = {"c": ((3, "<=3"), (6, "4-6"), (math.inf, "7+"))}
DEFAULT_DENSITY_BINS = ((5, "<=5"), (10, "6-10"), (math.inf, "11+"))


def density_bins(case: str) -> tuple[tuple[float, str], ...]:
    return DENSITY_BINS.get(case, DEFAULT_DENSITY_BINS)


def density_bin(case: str, density: int) -> str:
    """The tab:model-safety bin of an episode's density (most aircraft in the sector at once)."""
    return next(label for upper, label in density_bins(case) if density <= upper)


# Where a bin's density comes from, best first: a property of the scenario, so that a bin holds the same
# episodes in every policy's column.
BIN_BASES = {"nominal": "the plan's nominal density (marl_sa files: most flights in the sector at once at their "
                        "desired CAS)",
             "none": "the density policy none reached on the file",
             "own": "the policy's own density (a file with neither: its bins may differ between policies)"}


def _case_order(case: str) -> tuple:
    return (airspace.CASES.index(case), "") if case in airspace.CASES else (len(airspace.CASES), case)


BOOTSTRAP_RESAMPLES = 2000
CI_LEVEL = 0.95


def bootstrap_ci(groups: Sequence[Sequence[float]], rng: np.random.Generator,
                 resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float]:
    """A percentile interval (CI_LEVEL) of the mean over all values of ``groups`` (one group per weight seed).

    With one group, episodes are resampled; with several, seeds are resampled and then episodes within each
    drawn seed, so that the interval holds the spread between seeds as well as between episodes."""
    groups = [np.asarray([v for v in g if not math.isnan(v)], dtype=float) for g in groups]
    groups = [g for g in groups if g.size]
    if not groups:
        return math.nan, math.nan
    k = len(groups)
    sums, counts = np.zeros(resamples), np.zeros(resamples)
    picks = rng.integers(0, k, size=(resamples, k)) if k > 1 else np.zeros((resamples, 1), dtype=np.int64)
    for slot in range(k):
        for j, g in enumerate(groups):
            reps = np.flatnonzero(picks[:, slot] == j)
            if reps.size:
                draw = g[rng.integers(0, g.size, size=(reps.size, g.size))]
                sums[reps] += draw.sum(axis=1)
                counts[reps] += g.size
    lo, hi = np.quantile(sums / counts, [(1 - CI_LEVEL) / 2, (1 + CI_LEVEL) / 2])
    return float(lo), float(hi)


METRICS = tuple(key for key, _ in SUMMARY_METRICS)
CELL_COLUMNS = ("episodes", "seeds", "density_mean",
                *(f"{key}_{s}" for key in METRICS for s in ("mean", "std", "ci_low", "ci_high")))


def episodes_frame(rows: Sequence[dict] | pd.DataFrame) -> pd.DataFrame:
    """Rows of episodes.csv (dicts of its text, or a frame of them) as a frame of text in the columns of COLUMNS, in
    their order; "" where a row, or a file of an older version, has no value."""
    import pandas as pd

    return pd.DataFrame(rows).reindex(columns=list(COLUMNS), fill_value="").fillna("")


def _numbers(frame: pd.DataFrame, columns: Iterable[str]) -> pd.DataFrame:
    """``frame`` with ``columns`` as floats: NaN where a cell is empty or no number."""
    import pandas as pd

    return frame.assign(**{c: pd.to_numeric(frame[c], errors="coerce").astype(float) for c in columns})


def _row_order(frame: pd.DataFrame) -> list[int]:
    """Positions of the rows of an `episodes_frame` sorted by what they hold: policy, weight seed, case, scenario,
    generator seed and index (numbers in them by value), then every column's text. The order of episodes.csv is
    the order in which the workers finished; this one is the same for the same rows in any order."""
    def natural(text: str) -> list:
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]

    key = [(r[0], natural(r[1]), _case_order(r[3]), natural(r[2]), natural(r[4]), natural(r[5]), r)
           for r in frame[list(COLUMNS)].astype(str).itertuples(index=False, name=None)]
    return sorted(range(len(key)), key=key.__getitem__)


def ok_episodes(frame: pd.DataFrame) -> pd.DataFrame:
    """The ok episodes of an `episodes_frame`, their metrics as numbers (NaN where empty), each in its density bin,
    in `_row_order` (so that nothing drawn from them depends on the order of the file's rows).

    ``bin_density`` is the scenario's: its plan's nominal density where a row of it has one, else the density
    policy none reached on it, else the episode's own; ``basis`` says which (a key of BIN_BASES)."""
    frame = frame.iloc[_row_order(frame)].reset_index(drop=True)
    frame = _numbers(frame, ("density", "nominal_density", *METRICS))
    ok = frame[frame.status == "ok"]
    scenario = ["case", "scenario"]
    nominal = frame.dropna(subset=["nominal_density"]).groupby(scenario).nominal_density.last()
    of_none = ok[ok.policy == "none"].groupby(scenario).density.last()
    ok = ok.join(nominal.rename("by_plan"), on=scenario).join(of_none.rename("by_none"), on=scenario)
    ok["basis"] = np.select([ok.by_plan.notna(), ok.by_none.notna()], ["nominal", "none"], "own")
    ok["bin_density"] = np.trunc(ok.by_plan.fillna(ok.by_none).fillna(ok.density))
    ok["bin"] = [density_bin(c, d) for c, d in zip(ok.case, ok.bin_density, strict=True)]
    return ok


def _cell(episodes: pd.DataFrame, rng: np.random.Generator) -> dict:
    """One policy's cell of the table: its episodes, weight seeds and own mean density, and per metric the mean,
    the population std (the spread of the episodes and seeds evaluated) and the bootstrap interval (by seed)."""
    cell = {"episodes": len(episodes), "seeds": episodes.weights_seed.nunique(),
            "density_mean": episodes.density.mean()}
    for key in METRICS:
        values = episodes[key].dropna()
        cell[f"{key}_mean"], cell[f"{key}_std"] = values.mean(), values.std(ddof=0)
        by_seed = [g.to_numpy() for _, g in episodes[key].groupby(episodes.weights_seed, sort=False)]
        cell[f"{key}_ci_low"], cell[f"{key}_ci_high"] = bootstrap_ci(by_seed, rng)
    return cell


def summary_table(ok: pd.DataFrame, policies: Sequence[str]) -> pd.DataFrame:
    """The table of `ok_episodes`: one row per (case, density bin), a case Average, and Overall; columns
    `summary_columns(policies)`: ``environment``, ``case``, ``density``, ``basis`` (of its episodes' bins, "+"
    between several) and, per policy P, ``P/<cell column>`` (CELL_COLUMNS)."""
    import pandas as pd

    slots = []  # (environment, case, density bin, its episodes), in the table's order
    for case in sorted(set(ok.case), key=_case_order):
        env, of_case = ENVIRONMENT_LABELS.get(case, case), ok[ok.case == case]
        slots += [(env, case, label, of_case[of_case.bin == label]) for _, label in density_bins(case)]
        slots.append((env, case, "Average", of_case))
    slots.append(("Overall", "", "Average", ok))
    counted = pd.concat([episodes.assign(slot=k) for k, (*_, episodes) in enumerate(slots)])
    counted = counted[counted.policy.isin(policies)]
    # One generator for the table, drawn from by slot, then policy by name (not the columns' order, which is the
    # order the policies first appear in), each cell's episodes in `_row_order`: the same rows, in any order, give
    # the same intervals.
    rng = np.random.default_rng(0)
    cells = {key: _cell(episodes, rng) for key, episodes in counted.groupby(["slot", "policy"], sort=True)}
    every = pd.MultiIndex.from_product([range(len(slots)), policies], names=["slot", "policy"])
    wide = pd.DataFrame.from_dict(cells, orient="index", columns=list(CELL_COLUMNS), dtype=float)
    wide = wide.reindex(every).unstack("policy")
    wide.columns = [f"{p}/{column}" for column, p in wide.columns]
    counts = [f"{p}/{c}" for p in policies for c in ("episodes", "seeds")]
    wide[counts] = wide[counts].fillna(0).astype(int)
    table = pd.DataFrame([slot[:3] for slot in slots], columns=["environment", "case", "density"])
    table["basis"] = ["+".join(sorted(set(episodes.basis), key=list(BIN_BASES).index)) for *_, episodes in slots]
    return table.join(wide)[summary_columns(policies)]


def summary_columns(policies: Sequence[str]) -> list[str]:
    return ["environment", "case", "density", "basis", *(f"{p}/{c}" for p in policies for c in CELL_COLUMNS)]


# The paper's number formats: NMACs and adherence to 3 decimals, LoS in whole seconds.
METRIC_DECIMALS = {"nmacs": 3, "speed_adherence": 3, "los_time_s": 0}


def _mean_std(mean: float, std: float, key: str = "nmacs") -> str:
    d = METRIC_DECIMALS[key]
    return "-" if math.isnan(mean) else f"{mean:.{d}f} ± {std:.{d}f}"


def summary_markdown(table: pd.DataFrame, policies: Sequence[str], ok: pd.DataFrame, failed: int) -> str:
    """summary.md: `summary_table`'s means and stds in the layout of tab:model-safety, and how it was made from
    ``ok`` (`ok_episodes`); ``failed`` episodes were left out."""
    used = ok.groupby("basis", sort=False).size()
    seeds = ok.groupby("policy").weights_seed.nunique().reindex(policies, fill_value=0)
    pooled = bool((seeds > 1).any())
    lines = [
        "# Evaluation summary (layout of tab:model-safety)",
        "",
        "Mean ± std (population) over ok episodes" + (" and weight seeds" if pooled else "")
        + "; 95% bootstrap intervals in summary.csv. "
        "Density bins by " + "; ".join(f"{BIN_BASES[b]} for {n} episode(s)" for b, n in used.items()) + ". "
        "Speed adherence: share of aircraft-seconds within 10 kt of the desired CAS, 10 kt included. LoS time: "
        "pair-seconds in loss of separation (5 NM). NMACs: aircraft pairs closer than 500 ft. Episodes: ok "
        "episodes per policy" + (f". {failed} failed episode(s) are not counted (see episodes.csv)." if failed
                                 else "."),
        "",
    ]
    if pooled:
        lines[2:2] = ["Weight seeds: " + ", ".join(f"{p} {n}" for p, n in seeds.items()) + ".", ""]
    head = ["Environment", "Density", "Episodes", *(f"{p} {label}" for p in policies for _, label in SUMMARY_METRICS)]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("| " + " | ".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + " |")
    shown = table.environment.where(table.environment != table.environment.shift(), "")  # once per environment
    for env, row in zip(shown, table.to_dict("records"), strict=True):
        counts = [str(row[f"{p}/episodes"]) for p in policies]
        cells = [env, row["density"].replace("<=", "≤"), counts[0] if len(set(counts)) == 1 else "/".join(counts)]
        cells += [_mean_std(row[f"{p}/{k}_mean"], row[f"{p}/{k}_std"], k) for p in policies for k in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table(path: Path, table: pd.DataFrame) -> None:
    """``table`` as CSV, numbers to 6 significant digits and NaN empty, moved into place at once. Lines end in
    CRLF, as the csv module ends those of episodes.csv."""
    tmp = path.with_name(path.name + ".tmp")
    table.to_csv(tmp, index=False, float_format="%.6g", lineterminator="\r\n")
    tmp.replace(path)


def write_summary(out: Path, rows: Sequence[dict] | pd.DataFrame, policies: Sequence[str] | None = None) -> None:
    """summary.csv and summary.md of episode ``rows`` (dicts or an `episodes_frame`), one column group per policy
    (by default every policy of ``rows``, in their order)."""
    frame = episodes_frame(rows)
    policies = list(dict.fromkeys(frame.policy)) if policies is None else list(policies)
    ok = ok_episodes(frame)
    table = summary_table(ok, policies)
    write_table(out / "summary.csv", table)
    (out / "summary.md").write_text(summary_markdown(table, policies, ok, int((frame.status != "ok").sum())))


def paired_differences(rows: Sequence[dict] | pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """Policy ``a`` minus policy ``b`` on the scenarios both flew ok, per case and overall.

    Each scenario's value is its mean over the weight seeds evaluated on it. One row per case (and ``overall``)
    with ``pairs`` and, per metric, ``<metric>_diff`` (mean of a - b), ``_ci_low`` and ``_ci_high`` (bootstrap
    over the paired scenarios)."""
    import pandas as pd

    frame = episodes_frame(rows)
    ok = _numbers(frame[(frame.status == "ok") & frame.policy.isin([a, b])], METRICS)
    per_scenario = ok.groupby(["policy", "case", "scenario"])[list(METRICS)].mean().reset_index()
    pairs = per_scenario[per_scenario.policy == a].merge(per_scenario[per_scenario.policy == b],
                                                         on=["case", "scenario"], suffixes=("_a", "_b"))
    order = sorted(pairs.index, key=lambda i: (_case_order(pairs.case[i]), natural_key(Path(pairs.scenario[i]))))
    pairs = pairs.loc[order]
    rng = np.random.default_rng(0)
    out = []
    for case, sel in [*pairs.groupby("case", sort=False), ("overall", pairs)]:
        row = {"case": case, "pairs": len(sel)}
        for metric in METRICS:
            d = (sel[f"{metric}_a"] - sel[f"{metric}_b"]).dropna()
            row[f"{metric}_diff"] = d.mean()
            row[f"{metric}_ci_low"], row[f"{metric}_ci_high"] = bootstrap_ci([d.to_numpy()], rng)
        out.append(row)
    return pd.DataFrame(out, columns=["case", "pairs", *(f"{m}_{s}" for m in METRICS
                                                         for s in ("diff", "ci_low", "ci_high"))])
