"""docs/RESULTS.md from the row records: mean ± spread over seeds, the command and wall-clock of every row.

Every number is read from runs/experiments/<profile>/rows/<row>/seed<k>/record.json (and the drives'
records); nothing is typed in. A row without records is listed as not run yet, with its command.
Spread is the standard deviation over seeds (ddof 0: with 2 seeds, half their difference).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from tools.experiments.plan import ORDER, ROW_BY_NAME, TABLES, Profile
from tools.experiments.plots import write_plots
from tools.experiments.rows import store_stats

log = logging.getLogger(__name__)

Record = dict
Metric = Callable[[Record], float | None]

FIELD = (("NLL_SLP", "nll_slp"), ("NLL_SLP*", "nll_slp_all"), ("NLL_DP", "nll_dp"), ("dir. acc.", "dir_acc"))
GRAPH = (("IoU", "iou"), ("F1", "f1"), ("F1 (paper protocol)", "f1_paper"))
SHORT = (("NLL_SLP", "nll_slp"), ("NLL_DP", "nll_dp"), ("dir. acc.", "dir_acc"), ("IoU", "iou"), ("F1", "f1"))
CONTINUAL = (("dir. acc.", "dir_acc"), ("IoU", "iou"), ("NLL_DP", "nll_dp"))


def load_records(root: Path) -> dict[str, list[Record]]:
    """Row name -> its seeds' records, seed order."""
    out: dict[str, list[Record]] = {}
    for path in sorted(root.glob("rows/*/seed*/record.json")):
        record = json.loads(path.read_text())
        out.setdefault(record["row"], []).append(record)
    return {k: sorted(v, key=lambda r: r["seed"]) for k, v in out.items()}


def town_mean(evals: dict, metric: str, part: str = "model") -> float | None:
    """A metric averaged over towns, each town weighted equally (towns where it is undefined are left out)."""
    v = [e[part].get(metric) if part == "model" else e["map"].get(metric) for e in evals.values()]
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def field_metric(metric: str, key: str = "eval", part: str = "model") -> Metric:
    """The town mean of `metric` in a record's evaluation `key`."""
    return lambda r: town_mean(r[key], metric, part) if key in r else None


def nll_total(r: Record) -> float | None:
    """NLL = NLL_SLP + NLL_DP, the paper's column (docs/method.md §6)."""
    a, b = field_metric("nll_slp")(r), field_metric("nll_dp")(r)
    return None if a is None or b is None else a + b


def cell(records: Sequence[Record], metric: Metric, digits: int = 3) -> str:
    """`mean ± spread` over the seeds where `metric` is defined."""
    v = [x for x in (metric(r) for r in records) if x is not None]
    if not v:
        return "–"
    return f"{np.mean(v):.{digits}f} ± {np.std(v):.{digits}f}" if len(v) > 1 else f"{v[0]:.{digits}f}"


def row_command(profile: Profile, row: str) -> str:
    """The one command that (re)produces a row."""
    return f"python -m tools.experiments run --profile {profile.name} --only {row}"


def table(records: dict[str, list[Record]], rows: Sequence[str], columns: Sequence[tuple[str, Metric]],
          profile: Profile) -> list[str]:
    """A markdown table: one line per row with its columns, seeds and wall-clock per seed."""
    head = ["row", *(c for c, _ in columns), "seeds", "wall-clock per seed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in rows:
        label = ROW_BY_NAME[name].label
        recs = records.get(name, [])
        if not recs:
            lines.append(f"| {label} | not run yet: `{row_command(profile, name)}` |" + " |" * (len(head) - 2))
            continue
        wall = np.mean([r["wall_s"] for r in recs])
        cells = [cell(recs, m) for _, m in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {len(recs)} | {wall / 60:.1f} min |")
    return lines


def columns_for(kind: str) -> list[tuple[str, Metric]]:
    """The columns of one table kind of plan.TABLES."""
    if kind == "field":
        nll = [(c, field_metric(m)) for c, m in FIELD[:3]]
        return [*nll, ("NLL", nll_total), ("dir. acc.", field_metric("dir_acc"))]
    if kind == "graph":
        return [(c, field_metric(m)) for c, m in GRAPH] + [
            ("map GEO F1", field_metric("geo_f1", part="map")), ("map TOPO F1", field_metric("topo_f1", part="map"))]
    if kind == "continual":
        out = []
        for c, m in CONTINUAL:
            out += [(f"A {c}, after A", town_metric("eval_after_a", 0, m)),
                    (f"A {c}, after B", town_metric("eval", 0, m))]
        return out + [(f"B {c}, after B", town_metric("eval", 1, m)) for c, m in CONTINUAL[:2]]
    return [(c, field_metric(m)) for c, m in SHORT]


def town_metric(key: str, index: int, metric: str) -> Metric:
    """`metric` of the index-th town of a record's evaluation `key` (continual rows: 0 = A, 1 = B)."""
    def get(r: Record) -> float | None:
        evals = list(r.get(key, {}).values())
        return evals[index]["model"].get(metric) if len(evals) > index else None
    return get


def per_town(records: dict[str, list[Record]], metric: str) -> list[str]:
    """`metric` per evaluation town for every row that ran, and the two reference fields of tools/evaluate.py."""
    ran = [n for n in ORDER if n in records and not ROW_BY_NAME[n].continual]
    if not ran:
        return []
    towns = list(records[ran[0]][0]["eval"])
    lines = ["| row | " + " | ".join(towns) + " |", "|---|" + "---|" * len(towns)]
    for name in ran:
        cells = [cell(records[name], lambda r, t=t: r["eval"].get(t, {}).get("model", {}).get(metric)) for t in towns]
        lines.append(f"| {ROW_BY_NAME[name].label} | " + " | ".join(cells) + " |")
    first = records[ran[0]]
    for source, label in (("gt_field", "GT-lane field (the fitting's ceiling)"), ("uninformed", "uninformed field")):
        cells = [cell(first, lambda r, t=t, s=source: r["eval"][t]["baselines"].get(s, {}).get(metric)) for t in towns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def drives(towns: Path, profile: Profile) -> list[str]:
    """The drives of the profile: town, samples stored, the command and its wall-clock."""
    lines = ["| town | samples | command | wall-clock | CPU |", "|---|---|---|---|---|"]
    for town in (*profile.train, *profile.evaluate):
        record = towns / f"{town.name}.json"
        if not record.exists():
            lines.append(f"| {town.name} | not driven yet | | | |")
            continue
        step = json.loads(record.read_text())
        store = towns / town.name / "replay"
        samples = store_stats(store)["count"] if (store / "data.mdb").exists() else "?"
        lines.append(f"| {record.stem} | {samples} | `{step['command']}` | {step['wall_s'] / 60:.1f} min "
                     f"| {step['cpu_s'] / 60:.1f} min |")
    return lines


def commands(records: dict[str, list[Record]], profile: Profile) -> list[str]:
    """Per row: the one command, and the exact subprocess commands its first seed ran."""
    lines = []
    for name in ORDER:
        lines.append(f"- **{ROW_BY_NAME[name].label}** (`{name}`): `{row_command(profile, name)}`")
        recs = records.get(name)
        if not recs:
            lines.append("  — not run yet.")
            continue
        r = recs[0]
        cpu = np.mean([x["cpu_s"] for x in recs]) / 60
        lines.append(f"  — seeds {[x['seed'] for x in recs]}, {np.mean([x['wall_s'] for x in recs]) / 60:.1f} min "
                     f"wall and {cpu:.1f} min CPU per seed; seed {r['seed']} ran:")
        lines += ["", "  ```", *(f"  {s['command']}" for s in r["steps"]), "  ```", ""]
    return lines


def other_profiles(root: Path, shown: Profile) -> list[str]:
    """One line per other profile: its size, its command, and how many of its row records exist."""
    from tools.experiments.plan import PROFILES

    lines = []
    for p in PROFILES.values():
        if p.name != shown.name:
            n = len(list((root.parent / p.name).glob("rows/*/seed*/record.json")))
            lines.append(f"- profile `{p.name}` ({p.size_px}² px at {p.resolution_m} m/px, {p.rounds} × {p.steps} "
                         f"steps, {p.drive_s} s drives, seeds {list(p.seeds)}): "
                         f"`python -m tools.experiments run --profile {p.name}`; {n} row records so far"
                         + ("" if n else ", not run yet"))
    return [*lines, ""] if lines else []


def profile_sections(root: Path, shown: Profile) -> list[str]:
    """Per other profile that has row records (cpu256: the main rows at 256²): its rows in one table."""
    from tools.experiments.plan import PROFILES

    lines = []
    for p in PROFILES.values():
        records = load_records(root.parent / p.name)
        if p.name == shown.name or not records:
            continue
        rows = [n for n in (p.rows or ORDER) if not ROW_BY_NAME[n].continual]
        columns = [(c, field_metric(m)) for c, m in (*SHORT, GRAPH[2])]
        lines += [f"## Profile `{p.name}`: {p.size_px}² px at {p.resolution_m} m/px", "",
                  f"The same drives and evaluation towns, {p.rounds} rounds × {p.steps} steps × batch 16 per row and "
                  f"seed, seeds {list(p.seeds)}: `python -m tools.experiments run --profile {p.name}`, then "
                  f"`python -m tools.experiments report --profile {shown.name}` (this file).", "",
                  *table(records, rows, columns, p), ""]
    return lines


def split_note(records: dict[str, list[Record]], rows: tuple[str, ...]) -> list[str]:
    """What the learner trained on per data row: its spatial split of the training towns."""
    counts = [f"{name} {r['split']['train']} / {r['split']['held_out']} / {r['split'].get('guard', '?')}"
              for name in rows if (r := next(iter(records.get(name, [])), None)) and "split" in r]
    return ["The learner holds out, per town, the `[learner] val_region_m` squares of each run's world frame whose "
            "hash falls under `[learner] val_region_share` (at least one of a town that has two, never all of "
            "them), and trains only on samples whose crops, augmented, cannot reach a held-out one "
            "(learner/split.py). Samples trained on / held out / in the guard band between: "
            f"{', '.join(counts)}."] if counts else []


def alpha_note(records: dict[str, list[Record]]) -> list[str]:
    """The mean α_IB the "mean" row trained with: computed by its learner over its training samples."""
    values = [r["alpha_ib_mean"] for r in records.get("mean_ib", []) if r.get("alpha_ib_mean") is not None]
    if not values:
        return []
    return [f"The mean α_IB row trains with the mean α_IB its learner computed over its training samples "
            f"({', '.join(f'{v:.3f}' for v in values)} per seed; the paper's 0.122 is the row beside it)."]


def continual_note(records: dict[str, list[Record]], rows: tuple[str, ...]) -> list[str]:
    """Which towns the continual rows used and how their store evicts."""
    towns = next((r["train_towns"] for name in rows for r in records.get(name, [])), None)
    if not towns:
        return []
    return [f"Town A is {towns[0]}, town B {towns[1]}; A is scored on the regions its learner held out. The replay "
            "holds as many samples as town A has; adding B evicts by the row's policy (`[replay] reservoir`), and "
            "when B has more samples than the store holds FIFO keeps none of A."]


def write_report(root: Path, profile: Profile, out: Path, towns: Path) -> Path:
    """Write out/RESULTS.md and out/results/*.png from the records under `root`; returns the markdown path."""
    records = load_records(root)
    plots = write_plots(records, root, out / "results", profile)
    p = profile
    steps = p.rounds * p.steps
    md = [
        "# Results",
        "",
        f"Produced by `python -m tools.experiments run --profile {p.name}` and then "
        f"`python -m tools.experiments report --profile {p.name}`; every number below is read from the run records "
        f"under `runs/experiments/{p.name}/` and is regenerated by those two commands.",
        "",
        "## Budget, honestly",
        "",
        f"Profile `{p.name}`: {p.size_px}² px at {p.resolution_m} m/px, {p.rounds} rounds × {p.steps} steps × batch 16 "
        f"= {steps} steps ({steps * 16} augmented examples) per row and seed, seeds {list(p.seeds)}, one CPU thread "
        f"each. Training towns: {', '.join(t.name for t in p.train)}, {p.drive_s} s of simulated driving each, "
        f"a sample every {p.spacing_m} m. Evaluation: {', '.join(t.name for t in p.evaluate)} (never trained on), "
        f"at most {p.eval_samples} samples ≥ 10 m apart per town, graphs scored on the 256 px / 0.2 m grid "
        f"(docs/method.md §10). The paper trains 1.4 M parameters on 175,700 samples for up to 1000 epochs; "
        f"this is {steps} "
        "steps per row on the samples of the drives below, so the numbers are noisy and small differences between "
        "rows mean nothing. Compare orderings with the spread in mind, and our NLL_DP (pmf targets) with the "
        "paper's only in order (docs/method.md §6). Wall-clock times come from a 2-core machine shared with other "
        "jobs (the runs are niced): the CPU times are the better measure of cost.",
        "",
        *(["**The smoke profile only proves the pipeline end to end**: its nets are barely trained and its "
            "numbers say nothing about the method.", ""] if p.name == "smoke" else []),
        *other_profiles(root, p),
        "## Data",
        "",
        *drives(towns, profile),
        "",
    ]
    for kind, (title, rows) in TABLES.items():
        md += [f"## {title}", "", *table(records, rows, columns_for(kind), profile), ""]
        if kind in plots:
            md += [f"![{kind}](results/{plots[kind].name})", ""]
        if kind == "data":
            md += [*split_note(records, rows), ""]
        if kind == "field":
            md += [*alpha_note(records), ""]
        if kind == "continual":
            md += [*continual_note(records, rows), ""]
    md += profile_sections(root, p)
    md += ["## Graph IoU per evaluation town", "", *per_town(records, "iou"), ""]
    for name in ("curves", "gallery"):
        if name in plots:
            md += [f"## {'Learning curves' if name == 'curves' else 'Gallery'}", "",
                   f"![{name}](results/{plots[name].name})", ""]
    md += ["## Commands", "", *commands(records, profile), ""]
    out.mkdir(parents=True, exist_ok=True)
    path = out / "RESULTS.md"
    path.write_text("\n".join(md))
    return path
