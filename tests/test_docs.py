"""The docs' code runs as written: the README's Python blocks in order (from a folder outside the checkout, printing
what their ``text`` blocks show), every other Python snippet in docs/*.md, and the scripts in docs/examples/."""

from __future__ import annotations

import contextlib
import io
import json
import re
import runpy
import shutil
import sys
from pathlib import Path

import pytest
from _learned_data import tiny_rollouts

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
EXCERPT = re.compile(r"^# excerpt from (\S+)")


def code_blocks(text: str) -> list[tuple[str, str | None]]:
    """The Python blocks of a Markdown text, each with the ``text`` block right after it (its output) or None."""
    blocks: list[tuple[str, str | None]] = []
    matches = list(FENCE.finditer(text))
    for i, match in enumerate(matches):
        if match.group(1) != "python":
            continue
        following = matches[i + 1] if i + 1 < len(matches) else None
        adjacent = following is not None and text[match.end() : following.start()].strip() == ""
        output = following.group(2) if adjacent and following.group(1) == "text" else None
        blocks.append((match.group(2), output))
    return blocks


def run_blocks(blocks: list[tuple[str, str | None]], where: str) -> None:
    """Execute the blocks in one namespace, in order; each prints exactly its output block (when it has one)."""
    namespace: dict[str, object] = {"__name__": "__readme__"}
    for index, (source, expected) in enumerate(blocks, start=1):
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            exec(compile(source, f"{where} block {index}", "exec"), namespace)
        if expected is not None:
            assert printed.getvalue() == expected, f"{where} block {index} printed {printed.getvalue()!r}"


def _run_example(monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> None:
    """Run ``docs/examples/<argv[0]>`` as a script with that command line."""
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(ROOT / "docs" / "examples" / argv[0]), run_name="__main__")


def test_the_readme_blocks_run_in_order_from_outside_the_checkout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocks = code_blocks((ROOT / "README.md").read_text())
    assert len(blocks) >= 5 and all(output is not None for _, output in blocks)
    monkeypatch.chdir(tmp_path)  # relative paths into the checkout would fail here
    monkeypatch.setattr(sys, "path", [p for p in sys.path if Path(p or ".").resolve() != ROOT])
    run_blocks(blocks, "README.md")


def test_a_wrong_block_fails_the_readme_test(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The check is not vacuous: the first block with its output edited, and a block with a broken name, both fail.
    blocks = code_blocks((ROOT / "README.md").read_text())
    monkeypatch.chdir(tmp_path)
    source, output = blocks[0]
    with pytest.raises(AssertionError, match="block 1 printed"):
        run_blocks([(source, (output or "") + "extra\n")], "README.md")
    with pytest.raises(AttributeError, match="Robott"):
        run_blocks([(source.replace("sf.Robot", "sf.Robott"), None)], "README.md")


def test_every_python_snippet_in_docs_runs_or_names_its_source() -> None:
    for page in sorted((ROOT / "docs").glob("*.md")):
        blocks = code_blocks(page.read_text())
        runnable = [(source, output) for source, output in blocks if not EXCERPT.match(source)]
        for source, _ in blocks:
            excerpt = EXCERPT.match(source)
            if excerpt:
                assert (ROOT / excerpt.group(1)).is_file(), f"{page.name}: excerpt names a missing file"
        run_blocks(runnable, page.name)


@pytest.mark.parametrize("script", ["label_statistics.py", "label_quality.py"])
def test_the_label_examples_run_on_a_labelled_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], script: str
) -> None:
    rollouts = tiny_rollouts(tmp_path / "rollouts.h5")
    options = {
        "label_quality.py": ["--epochs", "1", "--threads", "1", "--rows", "all"],
    }
    _run_example(monkeypatch, [script, str(rollouts), *options.get(script, [])])
    out = capsys.readouterr().out
    if script == "label_quality.py":
        report = json.loads(out)
        assert report["labels"] == "paper" and 0.0 <= report["test_auc"] <= 1.0
        shares = [report[cause]["share_of_negatives"] for cause in ("chunk failure", "later failure", "no failure")]
        assert sum(shares) == pytest.approx(1.0)
    else:
        assert "negative" in out.lower()


def test_label_noise_rescores_the_same_candidates(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    arguments = ["rescore", "--episodes-per-family", "1", "--horizon", "5", "--families", "reach"]
    _run_example(monkeypatch, ["label_noise.py", *arguments])
    report = json.loads(capsys.readouterr().out)
    assert report["scored_twice"] > 0 and 0.0 <= report["agreement"] <= 1.0


def test_compare_runs_prints_one_row_per_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np
    from _learned_data import synthetic_table

    from safefilter.eval.ablation import AblationEntry, ablation_table
    from safefilter.learned.calibrate import Calibration

    table = synthetic_table(contexts=40)
    rows = np.arange(len(table))
    logits = np.where(table.binary == 1, 2.0, -2.0) + np.linspace(-1.0, 1.0, rows.size)
    for run in ("a", "b"):
        entry = AblationEntry("Ours (full method)", "test", logits, Calibration(), 0.5)
        ablation_table(table, rows, [entry], tmp_path / run / "eval", causes=np.full(rows.size, 2))
    _run_example(monkeypatch, ["compare_runs.py", f"first={tmp_path / 'a'}", str(tmp_path / "b")])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[2].startswith("| first | ") and lines[3].startswith(f"| {tmp_path / 'b'} | ")
    assert lines[2].split("|")[2:] == lines[3].split("|")[2:]  # the same table scores the same


def test_compare_closed_loop_pairs_the_episodes_of_two_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def episode(seed: int, success: bool, times_s: list[float]) -> dict:
        outcomes = ["accept"] * len(times_s)
        return {"family": "reach", "method": "layered", "seed": seed, "success": success, "fallbacks": 1,
                "repairs": 0, "holds": int(not success), "violations": 0, "decision_time_s": times_s,
                "outcomes": outcomes}  # fmt: skip

    runs = {
        "ref": [episode(0, True, [0.001, 0.002]), episode(1, False, [0.001, 0.030]), episode(2, True, [0.001])],
        "new": [episode(0, True, [0.001, 0.002]), episode(1, True, [0.001, 0.004]), episode(2, True, [0.001])],
    }
    for name, episodes in runs.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "closed_loop.json").write_text(json.dumps({"episodes": episodes}))
    files = [str(tmp_path / name / "closed_loop.json") for name in runs]
    _run_example(monkeypatch, ["compare_closed_loop.py", *files])
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].startswith("| ref | 3 | 66.7 % | 5 | 1.00 |") and lines[3].startswith("| new | 3 | 100.0 % | 5 |")
    assert lines[2].endswith("| 3 | 0 | 1 | 0 |") and lines[3].endswith("| 3 | 0 | 0 | 0 |")  # fallbacks ... violating
    assert (
        "3 paired episodes, 3 with identical decisions; succeeds where the reference fails 1, fails where it"
        in (lines[4])
    )
    assert lines[4].endswith("succeeds 0 (sign test p = 1.00)")


def test_compare_repair_versions_finds_a_version_identical_to_itself(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    same = str(ROOT / "kinematic" / "repair.py")
    _run_example(monkeypatch, ["compare_repair_versions.py", same, "--cases", "8"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2].startswith("8 near-misses: repaired 8 (installed) / 8 (")
    assert lines[-1] == "same outcome, bit-identical chunk: 8"


def test_the_verifier_profile_and_backend_scripts_print_their_tables(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # The state-only checkpoint: no camera to render; torch.compile is left out (seconds of compilation).
    checkpoint = str(ROOT / "data" / "defaults" / "filter_state")
    argv = ["verifier_backends.py", "--checkpoint", checkpoint, "--calls", "4", "--block", "2", "--skip", "compile"]
    _run_example(monkeypatch, argv)
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    names = ["eager (nn.Module)", "TorchScript (eager model)", "fused (learned/fused.py)", "fused + TorchScript"]
    assert [row.split(" | ")[0] for row in rows[1:]] == [f"| {name}" for name in names]
    _run_example(monkeypatch, ["profile_verifier.py", "--checkpoint", checkpoint, "--calls", "3"])
    out = capsys.readouterr().out
    assert "| fused forward (`FusedForward(batch)`) |" in out and "| tensor operations per call, fused forward |" in out


def test_the_check_many_sharing_script_prints_its_saving(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _run_example(monkeypatch, ["check_many_sharing.py", "--candidates", "3", "--states", "4"])
    out = capsys.readouterr().out
    assert "check_many of N = 3 from one state, 4 states" in out and "% of the call" in out


def test_the_wide_steady_script_prints_latency_stages_and_coal_work(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = {}
    for option in ([], ["--origin-reach"]):
        _run_example(monkeypatch, ["wide_steady.py", "--robot", "ur10", "--chunks", "3", *option])
        out = capsys.readouterr().out
        assert "ur10: 9 wide chunks" in out and "sweep      median" in out and "sync_poses after" in out
        passed = int(re.search(r"9 wide chunks, (\d+) pass", out).group(1))  # type: ignore[union-attr]
        pairs = float(re.search(r"placements, ([\d.]+) pair distances", out).group(1))  # type: ignore[union-attr]
        runs[bool(option)] = (passed, pairs)
    # Reach from the axes is a tighter bound than from the origins: the same verdicts for no more coal work.
    assert runs[False][0] == runs[True][0] and 0 < runs[False][1] <= runs[True][1]


def test_compare_check_versions_finds_the_installed_check_equal_to_a_copy_of_itself(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    for name in ("checker", "sweep"):  # not the compiled kernels: a copy of those would compile afresh (~10 s)
        shutil.copy(ROOT / "kinematic" / f"{name}.py", tmp_path / f"{name}.py")
    argv = ["compare_check_versions.py", str(tmp_path), "--chunks", "2", "--states", "0", "--policy-chunks", "4"]
    _run_example(monkeypatch, argv)
    out = capsys.readouterr().out.splitlines()
    policy = [line for line in out if line.startswith("policy-like")]
    assert len(policy) == 1 and "12 checks" in policy[0] and "same outcome 12/12" in policy[0]  # 4 chunks, 3 passes
    lines = [line for line in out if line.startswith("wide, ")]
    assert [line.split(":")[0] for line in lines] == ["wide, panda", "wide, ur10"]
    other = sys.modules["other_kinematic.checker"]
    assert Path(other.__file__).parent != ROOT / "kinematic"  # the copy ran, not the installed module
    for line in lines:
        assert "6 checks" in line and "same outcome 6/6" in line


def test_the_decision_tail_script_prints_the_slowest_decisions(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    checkpoint = str(ROOT / "data" / "defaults" / "filter_state")
    argv = ["decision_tail.py", "--states", "6", "--checkpoint", checkpoint, "--top", "2"]
    _run_example(monkeypatch, argv)
    out = capsys.readouterr().out
    assert "6 decisions: p50" in out and "slowest decisions" in out and "repairs," in out


def test_the_repair_profile_prints_its_phases(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _run_example(monkeypatch, ["profile_repair.py", "--cases", "8", "--top", "3"])
    out = capsys.readouterr().out
    for row in (
        "| re-check of each candidate |",
        "| OSQP solve (ADMM, polishing) |",
        "| KKT check of the loose pass |",
    ):
        assert row in out
    assert "## cProfile:" in out and "tottime" in out


def test_the_ee_mapping_script_times_both_paths(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _run_example(monkeypatch, ["ee_mapping_speed.py", "--states", "3", "--candidates", "2", "--repeats", "1"])
    out = capsys.readouterr().out
    assert "6 chunks of EEDelta (K = 5) from 3 states" in out and "waypoints_pinocchio :" in out
    largest = float(re.search(r"largest difference  : (\S+) rad", out).group(1))  # type: ignore[union-attr]
    assert largest < 1e-12


def _scored_rollouts(path: Path, m: int = 1) -> Path:
    """Two episodes (one successful, one failed at step 14) of two planning groups of N = 2 scored candidates."""
    import h5py
    import numpy as np

    never = np.iinfo(np.int64).max
    episodes = [  # (success, t_fail of the episode, executed per group, failure step of each candidate, never = none)
        (True, -1, [0, 0], [[never, never], [never, never]]),
        (False, 14, [0, 1], [[30, never], [3, 9]]),
    ]
    with h5py.File(path, "w") as handle:
        for index, (success, t_fail, executed, steps) in enumerate(episodes):
            demo = handle.create_group(f"data/demo_{index}")
            demo.attrs.update(success=success, failed=not success, t_fail=t_fail)
            cand = demo.create_group("candidates")
            cand["t"] = np.array([0, 5])
            cand["chunks"] = np.zeros((2, 2, 5, 7))
            cand["executed"] = np.array(executed)
            step = np.repeat(np.array(steps)[..., None], m, axis=-1)
            step[..., 1:] = never  # the other continuations never fail
            cand["outcomes/failed"] = step != never
            cand["outcomes/t_fail"] = np.where(step == never, -1, step)
    return path


def test_label_horizon_prints_the_hand_computed_labels(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Hand computation (K = 5): at h = 0 only the own-chunk failure (step 3) is negative; at h = 20 the executed
    # chunk failing at step 9 too, which leaves the failed episode's second step without a positive candidate.
    # The window rule at h = 20 also marks the failed episode's first executed chunk (14 - 0 <= 25).
    rollouts = _scored_rollouts(tmp_path / "rollouts.h5")
    _run_example(monkeypatch, ["label_horizon.py", str(rollouts), "--horizons", "0,20"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "2 episodes, 4 executed chunks, K = 5"
    assert lines[2:] == [
        "causal | 0 | 12.5 % / 0.0 % | 1.000 / 1.000 | 0.000 | 0.0 % | 1.25",
        "causal | 20 | 25.0 % / 25.0 % | 1.000 / 0.500 | 0.500 | 25.0 % | 1.25",
        "window | 0 | 12.5 % / 0.0 % | 1.000 / 1.000 | 0.000 | 0.0 % | 1.25",
        "window | 20 | 37.5 % / 50.0 % | 1.000 / 0.000 | 1.000 | 25.0 % | 1.50",
    ]
    # Cut to K + 0 steps, the h = 20 labels are the h = 0 ones.
    _run_example(monkeypatch, ["label_horizon.py", str(rollouts), "--truncate", "0", str(tmp_path / "cut.h5")])
    _run_example(monkeypatch, ["label_horizon.py", str(tmp_path / "cut.h5"), "--horizons", "20"])
    assert (
        capsys.readouterr().out.splitlines()[3] == "causal | 20 | 12.5 % / 0.0 % | 1.000 / 1.000 | 0.000 | 0.0 % | 1.25"
    )
    # With M = 2 continuations one failure of the two makes a negative (y = 1[F < 0.5]); the labels are the same.
    _run_example(monkeypatch, ["label_horizon.py", str(_scored_rollouts(tmp_path / "m2.h5", m=2)), "--horizons", "20"])
    assert capsys.readouterr().out.splitlines()[2] == lines[3]


def test_trajectory_gap_scores_the_executed_chunks_of_a_fresh_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np
    import torch
    from _learned_data import tiny_pipeline_run

    from safefilter.learned.chunk_table import ChunkTable
    from safefilter.learned.metrics import trajectory_pass_rates

    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)
    data = tiny_rollouts(tmp_path / "tiny.h5")
    tiny_pipeline_run(data, tmp_path / "run")
    plot = tmp_path / "gap.png"
    _run_example(
        monkeypatch, ["trajectory_gap.py", str(data), f"a=b={tmp_path / 'run' / 'verifier'}", "--plot", str(plot)]
    )
    lines = capsys.readouterr().out.splitlines()
    table = ChunkTable.from_files(data, progress=False)
    executed = np.flatnonzero(table.candidate_index == -1)
    episodes = table.context_episode[table.context[executed]]
    rates = trajectory_pass_rates(table.binary[executed] == 1, episodes, table.episode_success[episodes])
    ok, failed = rates["pass_rate_success_episodes"], rates["pass_rate_failed_episodes"]
    assert lines[0].endswith(f"the labels' own pass rates {ok:.3f} / {failed:.3f}, gap {ok - failed:.3f}")
    assert lines[2].startswith("a=b | ") and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # At τ_p = 0 every chunk passes, so both pass rates are 1; with the precheck, a rejected chunk never passes.
    namespace = runpy.run_path(str(ROOT / "docs" / "examples" / "trajectory_gap.py"))
    for with_precheck in (False, True):
        result = namespace["score"](str(data), "a", tmp_path / "run" / "verifier", with_precheck)
        assert namespace["TAU_GRID"][0] == 0.0
        prechecked = table.passes_precheck[executed]
        expected = trajectory_pass_rates(
            prechecked if with_precheck else np.ones_like(prechecked), episodes, table.episode_success[episodes]
        )
        assert tuple(result["sweep"][0]) == pytest.approx(
            (
                expected["pass_rate_success_episodes"],
                expected["pass_rate_failed_episodes"],
                expected["pass_rate_success_episodes"] - expected["pass_rate_failed_episodes"],
            )
        )
