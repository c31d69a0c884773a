"""Evaluation: the ablation table's numbers and files, and a tiny end-to-end pipeline run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _learned_data import synthetic_table, tiny_config, tiny_pipeline_run, tiny_rollouts

from safefilter.core import InputError
from safefilter.eval.ablation import AblationEntry, ablation_table, executed_mask
from safefilter.eval.training_run import ROW_NAMES, evaluate_run
from safefilter.learned.calibrate import Calibration, calibration_from_dict
from safefilter.learned.checkpoint import load_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.evaluate import deployed_tau_p, group_ranking_accuracy, precheck_mask, predict, training_files
from safefilter.learned.verifier import LearnedVerifier

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


def test_ablation_table_writes_json_and_pngs(tmp_path: Path) -> None:
    table = synthetic_table(contexts=40)
    table.collision[:6] = 1  # the first two contexts fail the precheck
    rows = np.arange(len(table))
    valid = table.binary[rows] == 1
    # Row "perfect": logit +5 on valid chunks, -5 on invalid ones -> no error at 0.5.
    perfect = np.where(valid, 5.0, -5.0)
    everything = np.full(rows.size, 5.0)  # passes every chunk
    entries = [
        AblationEntry("pass all", "always passes", everything, Calibration(), 0.5),
        AblationEntry("perfect", "oracle", perfect, Calibration(), 0.5),
        AblationEntry("tempered", "oracle, T = 2", perfect, Calibration("temperature", 2.0), 0.9),
    ]
    causes = np.where(valid, 2, np.arange(rows.size) % 2)  # invalid chunks alternate chunk / later failure
    document = ablation_table(table, rows, entries, tmp_path, extra={"note": "test"}, causes=causes)
    on_disk = json.loads((tmp_path / "ablation.json").read_text())
    assert on_disk["note"] == "test" and [r["name"] for r in on_disk["rows"]] == ["pass all", "perfect", "tempered"]
    everything_row, perfect_row, tempered_row = document["rows"]
    assert everything_row["all"]["false_pass_rate"] == 1.0 and everything_row["all"]["false_reject_rate"] == 0.0
    assert everything_row["all"]["invalid_precision"] is None  # undefined (nothing rejected) -> null in JSON
    assert perfect_row["all"]["f1_invalid"] == 1.0 and perfect_row["group_ranking"]["accuracy"] == 1.0
    # sigmoid(5 / 2) = 0.924 >= 0.9 on valid chunks, sigmoid(-2.5) < 0.9: still perfect.
    assert tempered_row["all"]["accuracy"] == 1.0
    assert perfect_row["precheck_passed"]["n"] == len(table) - 6 == int(precheck_mask(table, rows).sum())
    assert everything_row["trajectory"]["n_success_episodes"] + everything_row["trajectory"]["n_failed_episodes"] == 10
    # The labels' own trajectory rates are the perfect row's: it agrees with every label.
    assert document["labels_trajectory"] == {
        k: v for k, v in perfect_row["trajectory"].items() if k.startswith("pass_rate")
    }
    assert set(document["labels_trajectory"]) == {"pass_rate_success_episodes", "pass_rate_failed_episodes"}
    assert "| perfect | 1.0000 | 1.0000 |" in (tmp_path / "ablation.md").read_text()
    assert perfect_row["auc"] == perfect_row["auc_precheck_passed"] == 1.0 and everything_row["auc"] == 0.5  # all tied
    by_cause = perfect_row["auc_by_cause"]["precheck_passed"]
    assert by_cause["chunk failure"]["auc"] == by_cause["later failure"]["auc"] == 1.0
    assert by_cause["no failure"]["negatives"] == 0
    assert by_cause["chunk failure"]["negatives"] + by_cause["later failure"]["negatives"] == int(
        (~valid & precheck_mask(table, rows)).sum()
    )
    assert "| perfect | 1.0000 | 1.0000 [1.0000, 1.0000] | 1.0000 (" in (tmp_path / "ablation.md").read_text()
    for name in ("reliability.png", "score_histogram.png", "roc_pr.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG


def test_executed_mask_takes_candidate_0_only_when_no_row_is_on_the_main_trajectory() -> None:
    table = synthetic_table(contexts=4)  # per context: the executed chunk (-1), then candidates 0 and 1
    rows = np.arange(len(table))
    assert np.array_equal(executed_mask(table, rows), table.candidate_index == -1)
    assert executed_mask(table, rows).sum() == 4
    # Causal labels score every candidate and have no main-trajectory row: candidate 0 was executed.
    causal = rows[table.candidate_index >= 0]
    assert np.array_equal(executed_mask(table, causal), table.candidate_index[causal] == 0)


def test_group_ranking_accuracy_by_hand() -> None:
    scores = np.array([0.9, 0.1, 0.5, 0.4, 0.6, 0.2])
    valid = np.array([1, 0, 1, 0, 0, 1], dtype=bool)
    groups = np.array([0, 0, 1, 1, 1, 2])
    # group 0: (0.9 > 0.1) 1 pair won; group 1: valid 0.5 vs 0.4 (win), 0.6 (loss); group 2 has no pair.
    assert group_ranking_accuracy(scores, valid, groups) == (2 / 3, 3)


def test_pipeline_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # the checkpoint records its data relative to the working directory
    data = tiny_rollouts(tmp_path / "tiny.h5")
    lines: list[str] = []
    summary = tiny_pipeline_run(data, tmp_path / "run", log=lines.append, lambda_rank_compare=0.5)
    run = tmp_path / "run"
    names = [row["name"] for row in summary["rows"]]
    assert names[:3] == list(ROW_NAMES) and len(names) == 5  # + conformal row + ranking row
    assert summary["split"]["chunks"]["test"] >= 0.08 * summary["data"]["chunks"]
    for name in ("ablation.json", "ablation.md", "reliability.png", "score_histogram.png", "roc_pr.png"):
        assert (run / "eval" / name).is_file()
    causes = json.loads((run / "eval" / "ablation.json").read_text())["rows"][2]["auc_by_cause"]["all"]
    assert sum(c["share_of_negatives"] for c in causes.values()) == pytest.approx(1.0)
    assert any("Raw Score Thresholding" in line for line in lines)
    verifier = LearnedVerifier.from_checkpoint(run / "verifier", robot_hash="abc123")
    assert verifier.tau_p == pytest.approx(summary["tau_p"])
    assert verifier.meta["tasks"] == ["reach", "push"] and verifier.meta["action_space"] == {"kind": "ee_delta"}
    assert verifier.meta["data"]["profile"] is None  # tiny_rollouts are not `safefilter rollout` files
    again = evaluate_run(run, out_dir=tmp_path / "eval2", progress=False, log=lambda _: None)
    assert [row["all"] for row in again["rows"][:3]] == [row["all"] for row in summary["rows"][:3]]
    # At a given τ_p (a filter's deployed one) only the full method's threshold changes: τ_p = 0 passes everything.
    given = evaluate_run(run, out_dir=tmp_path / "eval3", progress=False, log=lambda _: None, tau_p=0.0)
    assert given["rows"][2]["tau_p"] == 0.0 and given["rows"][2]["all"]["false_reject_rate"] == 0.0
    assert given["rows"][2]["all"]["false_pass_rate"] == 1.0 and given["rows"][:2] == again["rows"][:2]
    assert given["tau_choice"]["criterion"] == "given (--tau-p)"
    with pytest.raises(InputError, match="tau_p"):
        evaluate_run(run, out_dir=tmp_path / "eval4", progress=False, log=lambda _: None, tau_p=2.0)
    # Shipping re-chooses tau_p on the recorded validation split: the pipeline's own criterion gives its own tau_p.
    assert deployed_tau_p(run / "verifier", "f1_at_false_pass") == verifier.tau_p
    assert deployed_tau_p(run / "verifier", "checkpoint") == verifier.tau_p
    # Youden's J = 1 - FPR - FRR on the recorded validation split, written out here: no threshold does better.
    youden = deployed_tau_p(run / "verifier", "youden")
    model, meta = load_checkpoint(run / "verifier")
    table = ChunkTable.from_files(training_files(meta), state_spec=model.config.state_spec, with_images=False)
    rows = np.flatnonzero(np.isin(table.context_episode[table.context], meta["split"]["val_episodes"]))
    p = calibration_from_dict(meta["calibration"]).apply(predict(model, table, rows, with_images=False)[0])
    valid = table.binary[rows].astype(bool)

    def j(tau: float) -> float:
        return 1.0 - np.mean(p[~valid] >= tau) - np.mean(p[valid] < tau)

    assert all(j(youden) >= j(tau) - 1e-12 for tau in [*np.unique(p), 1.0 + 1e-9])
    with pytest.raises(InputError, match="criterion"):
        deployed_tau_p(run / "verifier", "accuracy")


def test_training_data_is_recorded_by_relative_name_and_content_hash(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from safefilter.core import DatasetError
    from safefilter.learned.evaluate import data_record, training_files

    (tmp_path / "datasets").mkdir()
    data = tmp_path / "datasets" / "r.h5"
    data.write_bytes(b"rollouts")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert data_record(data)["path"] == "r.h5"  # outside the working directory: the bare name, no machine path
    monkeypatch.chdir(tmp_path)
    record = data_record(data)
    assert record["path"] == str(Path("datasets") / "r.h5") and len(record["sha256"]) == 64
    meta = {"data": {"files": [record]}}
    assert training_files(meta) == [Path("datasets") / "r.h5"]
    moved = tmp_path / "moved.h5"
    moved.write_bytes(b"rollouts")
    assert training_files(meta, [moved]) == [moved]
    data.write_bytes(b"another dataset")  # the same name now holds other data: refused, never used silently
    with pytest.raises(DatasetError, match="content differs"):
        training_files(meta)
    with pytest.raises(DatasetError, match="trained on 1 files"):
        training_files(meta, [moved, moved])
    data.unlink()
    with pytest.raises(DatasetError, match="not there"):
        training_files(meta)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_table_with_non_finite_advantage_tilde_is_refused(bad: float) -> None:
    from safefilter.learned.chunk_table import ChunkTable
    from safefilter.learned.evaluate import predict
    from safefilter.learned.model import VerifierModel

    table = synthetic_table(contexts=8)
    columns = dict(vars(table))
    columns["advantage_tilde"] = columns["advantage_tilde"].copy()
    columns["advantage_tilde"][3] = bad
    with pytest.raises(InputError, match="advantage_tilde: expected finite values"):
        ChunkTable(**columns)
    table.advantage_tilde[3] = bad  # edited in place after the table was built
    model = VerifierModel(tiny_config())
    with pytest.raises(InputError, match="advantage_tilde: expected finite values"):
        predict(model, table, np.arange(4))
    with pytest.raises(InputError, match="advantage_tilde: expected finite values"):
        precheck_mask(table, np.arange(4))


def test_evaluation_helpers_refuse_bad_rows_and_scores() -> None:
    from safefilter.learned.evaluate import predict
    from safefilter.learned.model import VerifierModel

    table = synthetic_table(contexts=8)
    for rows in ([0, len(table)], [-1], [0.5], ["0"]):
        with pytest.raises(InputError, match="rows"):
            precheck_mask(table, np.asarray(rows))
    with pytest.raises(InputError, match="batch_size: expected an int >= 1"):
        predict(VerifierModel(tiny_config()), table, np.arange(4), batch_size=0)
    valid, groups = np.array([True, False, True]), np.zeros(3)
    for scores in ([0.1, np.nan, 0.3], [np.inf, 0.0, 0.3]):
        with pytest.raises(InputError, match="scores: expected finite values"):
            group_ranking_accuracy(np.asarray(scores), valid, groups)
    with pytest.raises(InputError, match=r"valid: expected shape \(3,\)"):
        group_ranking_accuracy(np.zeros(3), valid[:2], groups)
    with pytest.raises(InputError, match="valid: expected 0/1"):
        group_ranking_accuracy(np.zeros(3), np.array([0, 2, 1]), groups)
    with pytest.raises(InputError, match=r"groups: expected shape \(3,\)"):
        group_ranking_accuracy(np.zeros(3), valid, np.zeros(4))
