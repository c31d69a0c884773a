"""``make demo``: the kinematic precheck on a Panda at a table with boxes."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import safefilter as sf
from safefilter.eval.bench.kinematic import policy_like_cases
from safefilter.io import atomic_path
from safefilter.paths import DEFAULT_FILTER


def _hand_made(robot: sf.Robot) -> list[tuple[str, sf.KinematicChecker | None, np.ndarray, sf.State]]:
    """(title, checker or None for the default one, chunk, state)."""
    home = robot.home
    still = np.repeat(home[None], 5, axis=0)
    reach = still.copy()
    reach[:, 1] += np.linspace(0.02, 0.1, 5)  # lean forward over the table, 0.4 rad/s
    near_limit = home.copy()
    near_limit[3] = robot.upper[3] - 0.05
    beyond = np.repeat(near_limit[None], 5, axis=0)
    beyond[:, 3] += np.linspace(0.02, 0.1, 5)  # the elbow creeps past its upper limit at step 3
    fast = still.copy()
    fast[:, 0] += np.linspace(0.2, 1.0, 5)  # 4 rad/s shoulder swing
    folded = np.array([-1.966, 1.657, 0.093, -2.724, 0.716, 2.911, 0.655, 0.04, 0.04])
    fold = np.linspace(home, folded, 6)[1:]
    # Bring the hand to 6 cm above the table top, then descend 2 cm per step: the table is reached at step 3.
    ee_space = sf.EEDelta(dt=0.05, ik_iterations=3)
    drop = robot.frame_pose(home)[2, 3] - 0.06
    low = ee_space.waypoints(np.tile([0, 0, -drop / 40, 0, 0, 0, -1.0], (40, 1)), home, robot)[-1]
    descend = np.tile([0.0, 0.0, -0.02, 0.0, 0.0, 0.0, -1.0], (5, 1))
    no_limits = sf.Robot.from_preset(robot.name, velocity_limit=1e3, acceleration_limit=1e4)
    return [
        ("hold still at home", None, still, sf.State(home)),
        ("lean forward slowly", None, reach, sf.State(home)),
        ("elbow creeps past its limit", None, beyond, sf.State(near_limit)),
        ("shoulder swing too fast", None, fast, sf.State(home)),
        ("fold into itself (limits off)", sf.KinematicChecker(no_limits, sf.Scene()), fold, sf.State(home)),
        (
            "EEDelta: descend onto the table",
            sf.KinematicChecker(robot, sf.Scene.table_with_boxes(0), ee_space),
            descend,
            sf.State(low),
        ),
    ]


def run_demo() -> None:
    robot = sf.Robot.from_preset("panda")
    scene = sf.Scene.table_with_boxes(10, seed=0)
    action_space = sf.JointPosition(dt=0.05)
    checker = sf.KinematicChecker(robot, scene, action_space, margin=0.01)
    print(f"{robot}\nscene: table + {len(scene) - 1} boxes; {checker.collision.n_pairs} collision pairs")
    print(f"checker: margin {checker.margin * 1e3:.0f} mm, certified sweep between waypoints, dt {action_space.dt} s\n")
    for title, special, chunk, state in _hand_made(robot):
        verdict = (special or checker).check(chunk, state)
        print(f"- {title}: flags {verdict.flags.astype(int).tolist()}, {verdict.timings['total'] * 1e3:.2f} ms")
        print("    " + verdict.summary().replace("\n", "\n    "))
    fast_robot = sf.Robot.from_preset("panda", velocity_limit=1e3, acceleration_limit=1e4)

    print("\ntunnelling: a 4 mm wall between two free waypoints")
    wall = sf.Scene().add_box("wall", (0.3, 0.004, 0.4), ((0.45, 0.0, 0.35), (0, 0, 0, 1)))
    q_left, q_right = robot.home.copy(), robot.home.copy()
    q_left[0], q_right[0] = -0.5, 0.5
    for sweep in (False, True):
        tunnel = sf.KinematicChecker(fast_robot, wall, action_space, margin=0.0, sweep=sweep)
        verdict = tunnel.check(q_right[None], sf.State(q_left))
        print(f"- sweep {'on ' if sweep else 'off'}: " + verdict.summary().replace("\n", "\n    "))

    cases = policy_like_cases(checker, 300, K=5, seed=1)
    times, passed = [], 0
    for case in cases:
        start = time.perf_counter()
        passed += checker.check(case.chunk, case.state).passed
        times.append(time.perf_counter() - start)
    latency = np.array(times) * 1e3
    print(
        f"\n{len(cases)} random policy-like chunks (K=5): {passed} pass, {len(cases) - passed} reject; "
        f"check() p50 {np.median(latency):.3f} ms, p99 {np.percentile(latency, 99):.3f} ms"
    )


# ------------------------------------------------------------------------------------------- closed loop (main job)
_COLORS = {
    "accept": (0.2, 0.7, 0.2),
    "resampled": (1.0, 0.6, 0.0),
    "fallback": (0.9, 0.4, 0.0),
    "repair": (0.1, 0.4, 0.9),
    "retime": (0.55, 0.25, 0.8),
    "hold": (0.5, 0.5, 0.5),
    "reject": (0.85, 0.1, 0.1),
    "pass": (0.2, 0.7, 0.2),
}


def strip_episodes(checkpoint: Path, family: str, seed: int, out_path: Path) -> dict[str, object]:
    """One unfiltered (base) and one filtered (layered) episode from the same layout, as a PNG strip.

    Frames are the camera at each planning step. Borders: green, the policy's first chunk executed as proposed;
    orange, the scheduler resampled (or fell back); blue, a repaired chunk; purple, a chunk slowed along its path
    (retimed); grey, the safe hold. On the unfiltered row, red marks the chunks that the layered filter (run in the
    shadow, not acting) would have rejected.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safefilter.data.policy import env_and_policy
    from safefilter.data.sim.env import TaskEnv
    from safefilter.eval.closed_loop import (
        ClosedLoopConfig,
        _Method,
        checkpoint_profile,
        load_verifier,
        run_episode,
    )

    verifier = load_verifier(str(checkpoint))
    config = ClosedLoopConfig(
        families=(family,),
        methods=("base", "layered"),
        episodes=1,
        checkpoint=str(checkpoint),
        render_images=verifier.uses_image,  # the strip renders anyway; the states carry the image if it is read
    )
    env, policy = env_and_policy(family, checkpoint_profile(checkpoint), render_images=True)
    rows = {}
    for name in ("base", "layered"):
        frames: list[np.ndarray] = []
        shadow: list[_Method] = []

        def make(env: TaskEnv, name: str = name, shadow: list[_Method] = shadow) -> _Method:
            shadow.append(_Method("layered", config, env, verifier, np.random.default_rng(0)))
            return _Method(name, config, env, verifier, np.random.default_rng(0))

        def observe(state: sf.State, chunk: np.ndarray, shadow: list[_Method] = shadow) -> str:
            scheduler = shadow[0].scheduler
            assert scheduler is not None
            verdict = scheduler.filter.check(chunk, state, use_verifier=state.t >= config.warmup, use_repair=False)
            return "pass" if verdict.passed else "reject"

        result = run_episode(env, policy, make, seed, frames=frames, observer=observe if name == "base" else None)
        if name == "base":
            labels = ["reject" if mark == "reject" else "accept" for mark in result.marks]
        else:
            labels = [
                "resampled" if (outcome == "accept" and attempts > 1) else outcome
                for outcome, attempts in zip(result.outcomes, result.attempts)
            ]
        rows[name] = (frames, labels, result)
    env.close()
    columns = max(len(rows["base"][0]), len(rows["layered"][0]))
    figure, axes = plt.subplots(2, columns, figsize=(1.1 * columns, 2.8), squeeze=False)
    for r, name in enumerate(("base", "layered")):
        frames, labels, result = rows[name]
        status = "success" if result.success else (result.failure or "timeout")
        axes[r, 0].set_title(f"{name}: {status}", loc="left", fontsize=8)
        for c in range(columns):
            axis = axes[r, c]
            axis.set_xticks([])
            axis.set_yticks([])
            if c >= len(frames):
                axis.axis("off")
                continue
            axis.imshow(frames[c])
            for spine in axis.spines.values():
                spine.set_color(_COLORS[labels[c]])
                spine.set_linewidth(3)
    figure.suptitle(
        f"{family}, seed {seed}: green as proposed, orange resampled, blue repaired, purple slowed (retimed), grey"
        " hold; "
        "red = the filter would reject",
        fontsize=7,
    )
    figure.tight_layout()
    with atomic_path(out_path) as temporary:
        figure.savefig(temporary, format="png", dpi=110)
    plt.close(figure)
    return {name: {"success": rows[name][2].success, "failure": rows[name][2].failure} for name in rows}


def run_closed_loop_demo(
    checkpoint: Path = DEFAULT_FILTER, episodes: int = 5, out_dir: Path = Path("demo_out"), workers: int = 2
) -> str:
    """The main job of ``make demo``: base against the layered filter, a few episodes per family, plus a strip."""
    from safefilter.eval.closed_loop import ClosedLoopConfig, resolved_profile, run_closed_loop
    from safefilter.eval.report import markdown_table, summarize

    if not (checkpoint / "verifier.json").is_file():
        raise sf.CheckpointError(f"checkpoint: {checkpoint} holds no verifier checkpoint (see docs/verifier.md)")
    out_dir.mkdir(parents=True, exist_ok=True)
    config = ClosedLoopConfig(
        methods=("base", "layered"), episodes=episodes, checkpoint=str(checkpoint), workers=workers
    )
    summary = summarize(run_closed_loop(config))
    table = markdown_table(summary, "all")
    print(
        f"\nClosed loop, {episodes} episodes per family (same seeds for both methods; base policy at the"
        f" {resolved_profile(config)!r} pace its verifier was trained on; simulated controller {config.limits!r},"
        f" blend time T_b = {config.blend_s} s):\n{table}\n"
    )
    for family in config.families:
        print(f"{family}:\n{markdown_table(summary, family)}\n")
    # The strip shows a layout on which the unfiltered policy fails (the first of a few), where filtering shows.
    strip: dict[str, object] = {}
    for seed in range(config.seed_offset + 1, config.seed_offset + 7):
        strip = strip_episodes(checkpoint, "pick_place", seed, out_dir / "strip.png")
        if not strip["base"]["success"]:  # type: ignore[index]
            break
    print(f"strip of one unfiltered and one filtered episode: {out_dir / 'strip.png'} ({strip})")
    return table
