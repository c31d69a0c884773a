"""Curated safety mutants: each one breaks a safety-relevant line; the named tests must notice (issue 19).

Each mutant replaces one exact source line in a temporary copy of the repository (never the real tree), runs
``pytest -x -q -m "not slow"`` on the narrowest test files that should catch it, and counts as killed when they
fail. Run from the repository root: ``python tools/mutants.py`` (``make mutants``); ``--only NAME`` runs one.
The exit status is 1 when a mutant survives or a line to mutate is no longer found.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# Folders that map into the one `safefilter` namespace (pyproject's package-dir): linked into the copy's package.
LAYER_FOLDERS = ("kinematic", "learned", "scheduler", "data")


@dataclass(frozen=True)
class Mutant:
    """One mutation: in ``path``, the line containing ``old`` (exactly once) gets ``old`` replaced by ``new``."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    select: str = ""  # a pytest -k expression that narrows slow files to the tests that matter


# The scheduler's tests build a repair and a verifier each; these are the ones its fail-closed branches need.
_SCHEDULER_GUARDS = "tau_trunc or certify or faulty_verifier or infeasible"

MUTANTS = (
    # The five survivors the issue names.
    Mutant(
        "waypoint finiteness guard off",
        "kinematic/checker.py",
        "if not np.all(np.isfinite(waypoints)):",
        "if False:",
        ("tests/test_checker.py",),
        "non_finite or garbage",
    ),
    Mutant(
        "braking coefficient (n-1)/4",
        "kinematic/limits.py",
        "return np.where(np.isfinite(periods), (periods - 1.0) / 2.0, 0.0)",
        "return np.where(np.isfinite(periods), (periods - 1.0) / 4.0, 0.0)",
        ("tests/test_limits.py",),
    ),
    Mutant(
        "sweep certifies to margin/2",
        "kinematic/_kernels.py",
        "if d_lo[i] + d_hi[i] - b > 2.0 * pair_margin[p]:",
        "if d_lo[i] + d_hi[i] - b > pair_margin[p]:",
        ("tests/test_sweep.py",),
        "grazing or certified",
    ),
    Mutant(
        "repair-contract guard off",
        "safefilter/filter.py",
        "if repaired.status == Status.REPAIRED and (repaired.chunk is None or repaired.reasons or not repaired.passed)",
        "if False",
        ("tests/test_filter.py",),
    ),
    Mutant(
        "truncation at tau_trunc: >= to >",
        "scheduler/scheduler.py",
        "decision.truncated = a_hat is None or not a_hat >= self.tau_trunc",
        "decision.truncated = a_hat is None or not a_hat > self.tau_trunc",
        ("tests/test_scheduler.py",),
        _SCHEDULER_GUARDS,
    ),
    # One per limit class.
    Mutant(
        "position limit: upper bound ignored",
        "kinematic/limits.py",
        "return np.maximum(self.lower - path, path - self.upper)",
        "return self.lower - path",
        ("tests/test_limits.py",),
    ),
    Mutant(
        "velocity limit off",
        "kinematic/limits.py",
        "excess = np.abs(self.velocities(path)) - self.velocity_limit",
        "excess = np.abs(self.velocities(path)) - self.velocity_limit * 1e9",
        ("tests/test_limits.py",),
    ),
    Mutant(
        "acceleration limit ignores the current velocity",
        "kinematic/limits.py",
        "velocities = np.vstack([dq0, velocities])",
        "velocities = np.vstack([velocities[:1], velocities])",
        ("tests/test_limits.py",),
    ),
    Mutant(
        "braking stop at half distance",
        "kinematic/limits.py",
        "return path[-1] + (self.periods(speed) - 1.0) / 2.0 * step",
        "return path[-1] + (self.periods(speed) - 1.0) / 4.0 * step",
        ("tests/test_limits.py",),
    ),
    Mutant(
        "braking not checked by check()",
        "kinematic/checker.py",
        "reasons += self.braking_limit.violations(path)",
        "pass",
        ("tests/test_checker.py",),
    ),
    Mutant(
        "limit tolerance: NaN excess compares false",
        "kinematic/limits.py",
        "over = ~(excess <= LIMIT_TOLERANCE)",
        "over = excess > LIMIT_TOLERANCE",
        ("tests/test_limits.py",),
    ),
    Mutant(
        "compiled limit pass: acceleration unchecked",
        "kinematic/_kernels.py",
        "if has_dq0 or k >= 2:",
        "if False:",
        ("tests/test_limits.py",),
    ),
    # Collision and sweep.
    Mutant(
        "waypoint clearance: NaN distance clears",
        "kinematic/checker.py",
        "in_collision = ~(distance >= margin)",
        "in_collision = distance < margin",
        ("tests/test_checker.py",),
        "nan_distance",
    ),
    Mutant(
        "coal's NaN distance kept as NaN",
        "kinematic/collision.py",
        "return np.array([d if d == d else -np.inf for d in distances], dtype=np.float64)",
        "return np.array(distances, dtype=np.float64)",
        ("tests/test_checker.py",),
        "nan_distance",
    ),
    Mutant(
        "sweep: a NaN end distance settles its interval",
        "kinematic/_kernels.py",
        "if lo == lo and hi == hi:",
        "if True:",
        ("tests/test_sweep.py",),
        "exact_kernel",
    ),
    Mutant(
        "sweep off in the checker",
        "kinematic/checker.py",
        "open_ = ~(distance[:-1] + distance[1:] - motion > 2.0 * margin) & ~in_collision[:-1] & ~in_collision[1:]",
        "open_ = ~(distance[:-1] + distance[1:] - motion > 2.0 * margin) & ~in_collision[:-1] & False",
        ("tests/test_sweep.py",),
    ),
    Mutant(
        "sweep budget exhaustion passes",
        "kinematic/checker.py",
        "kind = ViolationKind.SWEEP_BUDGET if hit.budget_exhausted else collision.pair_kind[hit.pair]",
        "kind = ViolationKind.SWEEP_BUDGET if hit.budget_exhausted else collision.pair_kind[hit.pair]; continue",
        ("tests/test_checker.py",),
    ),
    # Fail-closed branches of the filter and the scheduler.
    Mutant(
        "a raising repair's chunk passes",
        "safefilter/filter.py",
        "except Exception as error:  # fail closed: a crashing repair leaves the chunk rejected",
        "except Exception as error:  # fail closed: a crashing repair leaves the chunk rejected\n"
        "            return Verdict(passed=True, status=Status.REPAIRED, chunk=verdict.chunk)",
        ("tests/test_filter.py",),
    ),
    Mutant(
        "repaired chunk not re-checked",
        "safefilter/filter.py",
        "if not recheck.passed:",
        "if False:",
        ("tests/test_filter.py",),
    ),
    Mutant(
        "a raising verifier passes",
        "safefilter/filter.py",
        'return [(None, None, f"verifier raised {type(error).__name__}: {error}")] * n',
        "return [(1.0, 1.0, None)] * n",
        ("tests/test_filter.py", "tests/test_scheduler.py"),
        "faulty_verifier",
    ),
    Mutant(
        "_certify accepts an unchecked chunk",
        "scheduler/scheduler.py",
        'if not verdict.info.get("kinematic_passed", False) or verdict.chunk is None:',
        "if False:",
        ("tests/test_scheduler.py",),
        _SCHEDULER_GUARDS,
    ),
    Mutant(
        "_certify accepts a swapped chunk",
        "scheduler/scheduler.py",
        "if not np.array_equal(decision.chunk, verdict.chunk):",
        "if False:",
        ("tests/test_scheduler.py",),
        _SCHEDULER_GUARDS,
    ),
    Mutant(
        "repair: braking overshoot is not a near-miss",
        "kinematic/repair.py",
        "if violation.kind in (ViolationKind.JOINT_LIMIT, ViolationKind.BRAKING):",
        "if violation.kind == ViolationKind.JOINT_LIMIT:",
        ("tests/test_filter.py",),
    ),
    # The reliability guards (issue 12): each fail-closed branch added there has a mutant.
    Mutant(
        "checkpoint document hash not compared",
        "safefilter/io.py",
        "if recorded != document_sha256(document):",
        "if False:",
        ("tests/test_io.py",),
    ),
    Mutant(
        "checkpoint weights hash not compared",
        "safefilter/io.py",
        "if hashlib.sha256(payload).hexdigest() != expected:",
        "if False:",
        ("tests/test_io.py", "tests/test_checkpoint.py"),
    ),
    Mutant(
        "state.obs handed out writable",
        "safefilter/core.py",
        "return MappingProxyType(",
        "return dict(",
        ("tests/test_core.py",),
    ),
    Mutant(
        "check() does not stop at the limits",
        "kinematic/checker.py",
        "if reasons and not complete:",
        "if False:",
        ("tests/test_checker.py",),
        "huge",
    ),
    Mutant(
        "verifier deadline not enforced",
        "safefilter/deadline.py",
        "if not job.done.wait(timeout_s):",
        "if not job.done.wait(None):",
        ("tests/test_filter.py",),
        "deadline",
    ),
    Mutant(
        "verifier busy with a late call is not refused",
        "safefilter/deadline.py",
        "if self._pending is not None and not self._pending.done.is_set():",
        "if False:",
        ("tests/test_filter.py",),
        "deadline",
    ),
    Mutant(
        "verifier of another action space accepted",
        "safefilter/filter.py",
        "check_verifier_fits(checker, verifier)",
        "pass",
        ("tests/test_compatibility.py",),
    ),
    Mutant(
        "verifier observations not checked per state",
        "safefilter/filter.py",
        "check_state_has(state, self._verifier_obs)",
        "pass",
        ("tests/test_compatibility.py",),
    ),
    # The compiled EEDelta controller (issue 17): the simulator runs it too, so only the Pinocchio reference can
    # tell a wrong kernel from the controller.
    Mutant(
        "compiled EE Jacobian lever sign",
        "kinematic/_ik_kernels.py",
        "jacobian[0, i] = w1 * d2 - w2 * d1",
        "jacobian[0, i] = w1 * d2 + w2 * d1",
        ("tests/test_action_space.py",),
    ),
    Mutant(
        "a colliding hold kept when the fingers' hold passes",
        "safefilter/filter.py",
        "if len(chunks) > 1 and not self.checker.check(chunks[0], state).passed:",
        "if False:",
        ("tests/test_filter.py",),
        "hold",
    ),
    Mutant(
        "compiled EE runaway hold off",
        "kinematic/_ik_kernels.py",
        "runaway_now = True",
        "runaway_now = False",
        ("tests/test_action_space.py",),
    ),
)


def _copy_repo(dest: Path) -> None:
    """The tracked and new files of the repository, with the layer folders linked into the package."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, check=True, capture_output=True, text=True
    ).stdout.splitlines()
    for name in files:
        source = REPO / name
        if name.startswith(".venv/") or not source.is_file():
            continue
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, target)
    for folder in LAYER_FOLDERS:
        (dest / "safefilter" / folder).symlink_to(Path("..") / folder)


def _apply(root: Path, mutant: Mutant) -> str:
    """Mutate the copy; returns the original text to restore (raises when the line is not found exactly once)."""
    path = root / mutant.path
    text = path.read_text()
    if text.count(mutant.old) != 1:
        raise LookupError(f"{mutant.path}: {mutant.old!r} found {text.count(mutant.old)} times, expected once")
    path.write_text(text.replace(mutant.old, mutant.new))
    return text


def _run(root: Path, mutant: Mutant) -> tuple[str, float]:
    original = _apply(root, mutant)
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1")
    start = time.perf_counter()
    try:
        result = subprocess.run(
            [
                *(sys.executable, "-m", "pytest", "-x", "-q", "-m", "not slow", "-p", "no:cacheprovider"),
                *(("-k", mutant.select) if mutant.select else ()),
                *mutant.tests,
            ],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
        )
    finally:
        (root / mutant.path).write_text(original)
    # pytest: 0 all passed (survived), 1 a test failed (killed); anything else is an error of the run itself.
    status = {0: "SURVIVED", 1: "killed"}.get(result.returncode, f"error (pytest exit {result.returncode})")
    return status, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", default=[], help="run only the mutants with this name")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    rows = []
    with tempfile.TemporaryDirectory(prefix="safefilter-mutants-") as tmp:
        root = Path(tmp)
        _copy_repo(root)
        for mutant in chosen:
            try:
                status, seconds = _run(root, mutant)
            except LookupError as error:
                status, seconds = f"line not found: {error}", 0.0
            rows.append((mutant, status, seconds))
            print(f"{status:>9}  {seconds:6.1f} s  {mutant.path}: {mutant.name}", flush=True)
    print("\n| mutant | file | tests | result | time [s] |\n|---|---|---|---|---|")
    for mutant, status, seconds in rows:
        tests = ", ".join(Path(t).name for t in mutant.tests)
        print(f"| {mutant.name} | {mutant.path} | {tests} | {status} | {seconds:.1f} |")
    killed = sum(status == "killed" for _, status, _ in rows)
    print(f"\n{killed}/{len(rows)} mutants killed, {sum(s for _, _, s in rows):.0f} s")
    return 0 if killed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
