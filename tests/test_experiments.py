"""The experiment tools: the plan covers every row of the experiment tables, and the report aggregates records."""

import json

from tools.experiments.plan import ORDER, PROFILES, ROW_BY_NAME, ROWS, TABLES
from tools.experiments.report import write_report


def test_the_plan_has_every_row_of_the_tables() -> None:
    overrides = {r.name: r.overrides for r in ROWS}
    assert overrides["alpha_ib"] == {}
    assert overrides["const"] == {"objective.alpha": "const", "objective.alpha_value": 0.1}
    # the mean row trains with the mean α_IB its learner computes, nothing typed in; the paper's 0.122 is a constant
    assert overrides["mean_ib"] == {"objective.alpha": "mean"} and overrides["bce"] == {"objective.alpha": "bce"}
    assert overrides["paper_mean_ib"] == {"objective.alpha": "const", "objective.alpha_value": 0.122}
    assert overrides["full_obs"] == {"labels.input_crop": "full"} and ROW_BY_NAME["full_obs"].input_crop == "full"
    assert overrides["supervised"] == {"labels.target": "gt_lanes"}
    assert overrides["world_model"] == {"world_model.enabled": True}
    assert overrides["no_augment"] == {"augment.geometric": False, "augment.photometric": False}
    assert [ROW_BY_NAME[r].towns for r in TABLES["data"][1]] == [1, 2, 3]
    assert {ROW_BY_NAME[r].continual for r in TABLES["continual"][1]} == {"reservoir", "fifo"}
    assert set(TABLES["field"][1]) == set(TABLES["graph"][1]) >= {"alpha_ib", "const", "mean_ib", "bce", "full_obs"}
    assert sorted(ORDER) == sorted(ROW_BY_NAME)
    for p in PROFILES.values():
        assert len(p.seeds) >= 2 and len(p.train) >= 2
    cpu = PROFILES["cpu"]
    paper = PROFILES["paper"]
    assert (cpu.size_px, cpu.resolution_m) == (128, 0.4) and (paper.size_px, paper.resolution_m) == (256, 0.2)
    assert len(cpu.train) == 3 and {"helsinki", "finland"} <= {t.world for t in cpu.evaluate}
    assert not {t.name for t in cpu.train} & {t.name for t in cpu.evaluate}  # never trained on


def record(row: str, seed: int, iou: float, nll_dp: float) -> dict:
    model = {"nll_slp": 0.5, "nll_slp_all": 0.1, "nll_dp": nll_dp, "dir_acc": 0.8, "iou": iou, "f1": 0.4,
             "f1_paper": 0.9}
    town = {"samples": 3, "model": model, "baselines": {"gt_field": dict(model, iou=0.9), "uninformed": dict(model)},
            "map": {"geo_f1": 0.3, "topo_f1": None, "apls": 0.1}}
    return {"row": row, "seed": seed, "profile": "smoke", "wall_s": 120.0, "cpu_s": 100.0,
            "curve": [{"step": 3, "loss": 50.0, "val": {"nll_slp": 0.6, "nll_dp": 3.0, "dir_acc": 0.5}}],
            "eval": {"random7": town, "helsinki1": dict(town, model=dict(model, iou=iou + 0.2))},
            "steps": [{"command": f"python -m learner.cli --replay S --out {row}", "wall_s": 120.0, "cpu_s": 100.0,
                       "log": "l"}]}


def test_the_report_gives_mean_and_spread_over_seeds_and_lists_rows_not_run(tmp_path) -> None:
    root = tmp_path / "runs"
    for seed, iou, nll_dp in ((0, 0.2, 2.0), (1, 0.4, 3.0)):
        d = root / "rows" / "alpha_ib" / f"seed{seed}"
        d.mkdir(parents=True)
        (d / "record.json").write_text(json.dumps(record("alpha_ib", seed, iou, nll_dp)))
    md = write_report(root, PROFILES["smoke"], tmp_path / "docs", tmp_path / "drives").read_text()
    lines = md.splitlines()
    graph = lines.index("## Graph (docs/method.md §11, second table)")
    # IoU per seed: town means 0.3 and 0.5 -> 0.400 ± 0.100; map TOPO F1 undefined everywhere
    assert lines[graph + 4] == ("| DSLP α_IB | 0.400 ± 0.100 | 0.400 ± 0.000 | 0.900 ± 0.000 | 0.300 ± 0.000 | – "
                                "| 2 | 2.0 min |")
    field = lines.index("## Dense field (docs/method.md §11, first table)")
    # NLL = NLL_SLP + NLL_DP: 2.5 and 3.5
    assert lines[field + 4].startswith("| DSLP α_IB | 0.500 ± 0.000 | 0.100 ± 0.000 | 2.500 ± 0.500 | 3.000 ± 0.500 |")
    assert "| plain BCE | not run yet: `python -m tools.experiments run --profile smoke --only bce` |" in md
    for png in ("field.png", "graph.png", "learning_curves.png"):
        assert (tmp_path / "docs" / "results" / png).stat().st_size > 1000
    assert "python -m learner.cli --replay S --out alpha_ib" in md
    assert "| finland1 | not driven yet | | | |" in md


def test_the_report_gives_the_256_profile_main_rows_beside_the_128_sweep(tmp_path) -> None:
    runs = tmp_path / "runs"
    for profile, seeds in (("smoke", (0,)), ("cpu256", (0, 1))):
        for seed in seeds:
            d = runs / profile / "rows" / "bce" / f"seed{seed}"
            d.mkdir(parents=True)
            (d / "record.json").write_text(json.dumps(record("bce", seed, 0.1 * (seed + 1), 2.0)))
    md = write_report(runs / "smoke", PROFILES["smoke"], tmp_path / "docs", tmp_path / "drives").read_text()
    lines = md.splitlines()
    section = lines.index("## Profile `cpu256`: 256² px at 0.2 m/px")
    body = lines[section:lines.index("## Graph IoU per evaluation town")]
    # IoU town means 0.2 and 0.3 -> 0.250 ± 0.050; the profile's rows that did not run are listed with their command
    assert ("| plain BCE | 0.500 ± 0.000 | 2.000 ± 0.000 | 0.800 ± 0.000 | 0.250 ± 0.050 | 0.400 ± 0.000 "
            "| 0.900 ± 0.000 | 2 | 2.0 min |") in body
    assert "| DSLP α_IB | not run yet: `python -m tools.experiments run --profile cpu256 --only alpha_ib` |" \
           " | | | | | | |" in body
    assert PROFILES["cpu256"].rows[:2] == ("alpha_ib", "bce")
    assert (PROFILES["cpu256"].size_px, PROFILES["cpu256"].resolution_m) == (256, 0.2)


def test_a_rows_learner_config_resolves_and_its_split_is_counted_by_role(tmp_path) -> None:
    from learner.config import load_learner_settings
    from replay.config import ReplayConfig
    from replay.store import Encoded, ReplayWriter
    from tests.learner_support import sample_at
    from tools.experiments.rows import RowRun, learner_config, learner_settings, split_counts

    run = RowRun(ROW_BY_NAME["mean_ib"], 0, PROFILES["smoke"], tmp_path, "cpu")
    (tmp_path / "round0.toml").write_text(learner_config(run, 0))
    cfg = load_learner_settings(tmp_path / "round0.toml").learner  # what the row's learner process reads
    assert cfg.objective.alpha == "mean" and cfg.publish == "always" and cfg.labels.size_px == 128
    writer = ReplayWriter(tmp_path / "replay", ReplayConfig())
    writer.append([Encoded.of(sample_at("a", i, "run0", 10.0 * i)) for i in range(50)])
    writer.close()
    counts = split_counts(tmp_path / "replay", learner_settings(run, 0).learner)
    assert set(counts) == {"train", "held_out", "guard"} and sum(counts.values()) == 50 and all(counts.values())
