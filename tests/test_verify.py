"""marl_sa.evaluation.verify: rows of an evaluation folder flown again must come out the same, and a changed row is
named."""

from __future__ import annotations

import csv
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from marl_sa.evaluation import cli as E
from marl_sa.evaluation import results as RESULTS
from marl_sa.evaluation import verify

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "eval"
    code = E.main(["--policy", "tf=checkpoints/transformer-1", "none", "--cases", "a", "--episodes", "2",
                    "--backend", "fast", "--crosscheck", "0", "--no-tracks", "--time-limit", "300", "--out", str(out)])
    assert code == E.EXIT_OK
    return out


def _copy(results, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(results, folder)
    return folder


def _rewrite(folder, change):
    rows = RESULTS.read_rows(folder / "episodes.csv")
    change(rows)
    with open(folder / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(RESULTS.COLUMNS))
        w.writeheader()
        w.writerows(rows)


def test_every_row_of_a_fresh_folder_comes_out_the_same(results, capsys):
    assert verify.main([str(results), "--rows", "2"]) == verify.EXIT_OK
    said = capsys.readouterr().out
    assert "4 of 4 rows" in said and said.count(": same") == 4


def test_a_changed_metric_is_named_and_fails_the_exit_status(results, tmp_path, capsys):
    folder = _copy(results, tmp_path)

    def change(rows):
        tf = next(r for r in rows if r["policy"] == "tf")
        tf["speed_adherence"] = str(float(tf["speed_adherence"]) + 0.048)

    _rewrite(folder, change)
    assert verify.main([str(folder), "--rows", "2", "--policy", "tf"]) == verify.EXIT_DIFFERED
    said = capsys.readouterr().out
    assert "DIFFERS: speed_adherence: committed" in said and "1 of 2 rows" in said


def test_a_row_whose_scenario_file_is_gone_is_flown_from_the_generator(results, tmp_path, capsys):
    folder = _copy(results, tmp_path)
    shutil.rmtree(folder / "scenarios")
    _rewrite(folder, lambda rows: [r.update(path=f"/nowhere/{r['scenario']}.scn") for r in rows])
    assert verify.main([str(folder), "--rows", "1", "--policy", "none"]) == verify.EXIT_OK
    assert "1 of 1 rows" in capsys.readouterr().out


def test_a_gone_checkpoint_is_a_differing_row_not_a_traceback(results, tmp_path, capsys):
    folder = _copy(results, tmp_path)
    _rewrite(folder, lambda rows: [r.update(policy_spec="/nowhere/policy.safetensors") for r in rows
                                   if r["policy"] == "tf"])
    assert verify.main([str(folder), "--rows", "1", "--policy", "tf"]) == verify.EXIT_DIFFERED
    assert "its checkpoint /nowhere/policy.safetensors is gone" in capsys.readouterr().out


def test_rows_are_drawn_per_column_and_seed_without_replacement():
    rows = [dict(policy=p, weights_seed=s, status="ok", scenario=f"x{i}") for p in "ab" for s in ("0", "1")
            for i in range(5)]
    rows.append(dict(policy="a", weights_seed="0", status="failed: x", scenario="bad"))
    got = verify.pick_rows(rows, 2, np.random.default_rng(0))
    keys = [(r["policy"], r["weights_seed"]) for r in got]
    assert sorted(set(keys)) == [("a", "0"), ("a", "1"), ("b", "0"), ("b", "1")]
    assert all(keys.count(k) == 2 for k in set(keys)) and all(r["status"] == "ok" for r in got)
    assert len({id(r) for r in got}) == len(got)


def test_usage_errors_are_one_line(tmp_path, capsys):
    assert verify.main([str(tmp_path)]) == verify.EXIT_USAGE
    assert verify.main([str(tmp_path), "--rows", "0"]) == verify.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)


def test_rows_name_the_files_relative_to_the_working_directory(results):
    rows = RESULTS.read_rows(results / "episodes.csv")
    tf = next(r for r in rows if r["policy"] == "tf")
    assert tf["policy_spec"] == "checkpoints/transformer-1/policy.safetensors"
    none = next(r for r in rows if r["policy"] == "none")
    assert none["policy_spec"] == "none"
    assert RESULTS.recorded_path("/") == "/"


README_TABLE_FOLDERS = ("recipe", "signed")


@pytest.mark.slow
@pytest.mark.parametrize("folder", README_TABLE_FOLDERS)
def test_the_committed_results_table_comes_out_of_the_committed_code_and_checkpoints(folder, capsys):
    # Two rows of each column of the README's table (none and each weight seed of the recipe; each weight
    # seed of the departure), flown again from the generator's files with the committed checkpoints: every
    # metric as committed.
    code = verify.main([str(REPO / "experiments" / "results" / folder), "--rows", "2"])
    out = capsys.readouterr().out
    assert code == verify.EXIT_OK, out


VERIFIED_FOLDERS = ("open_choices/heldout-greedy", "open_choices/heldout-sampled", "open_choices/heldout-paper-scale",
                    "open_choices/round3-signed", "open_choices/round4", "open_choices/late", "recipe/sampled-200",
                    "signed/greedy-200", "signed/sampled-200", "shipped", "mvp")


def _committed_files() -> set[str]:
    listed = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout: the committed files cannot be listed")
    return set(listed.stdout.split())


def _committed_tables(committed: set[str]) -> list[Path]:
    return sorted(REPO / f for f in committed if f.startswith("experiments/results/") and f.endswith("/episodes.csv"))


def test_every_committed_results_row_names_a_baseline_or_a_committed_policy_file():
    # A row is regenerable only from files in the repository: its policy must be none, mvp or a committed
    # checkpoint named relative to the checkout (a local runs/ file is gone on the next machine).
    committed = _committed_files()
    tables = _committed_tables(committed)
    assert tables, "no committed episodes.csv found"
    wrong = {}
    for table in tables:
        specs = {r["policy_spec"] for r in RESULTS.read_rows(table)}
        bad = sorted(s for s in specs if s not in RESULTS.BASELINES and s not in committed)
        if bad:
            wrong[str(table.relative_to(REPO))] = bad[:3]
    assert not wrong, f"rows naming files that are not committed: {wrong}"


def test_every_committed_results_table_is_verified_by_a_slow_test():
    results = REPO / "experiments" / "results"
    folders = {str(t.parent.relative_to(results)) for t in _committed_tables(_committed_files())}
    assert folders == set(VERIFIED_FOLDERS) | set(README_TABLE_FOLDERS)


@pytest.mark.slow
@pytest.mark.parametrize("folder", VERIFIED_FOLDERS)
def test_the_committed_ab_scores_come_out_of_the_committed_code_and_policies(folder, capsys):
    # One row of each policy column and weight seed of the A/B scores that open_choices.md cites as evidence.
    code = verify.main([str(REPO / "experiments" / "results" / folder), "--rows", "1"])
    out = capsys.readouterr().out
    assert code == verify.EXIT_OK, out
