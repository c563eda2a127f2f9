"""Benchmark one control step against pink's ``solve_ik``, in one process, interleaved rounds.

Run: ``python studies/bench_step.py [--rounds R] [--steps N] [--points 4 16 50 200 500]
[--robot panda kinova.toml]`` (continuous joints: a Kinova file beside the Panda).
Times, on the Panda, pink's step (FrameTask + PostureTask, daqp; ``configuration.update``
included, the forward kinematics it needs) against our controller's full ``compute``:
the numpy closed-form constrained law, the compiled one and the compiled QP law (daqp,
joint position and velocity limits) for each m, the compiled ones also with the measurement
gate on (``gate=True``, the default of the image loops and of ``serve``); then, at the first
m, the QP law with a posture task (weighted and strict priority) and with visibility rows,
numpy and compiled; the compiled constrained and QP laws with the goal's rate fed forward
(``s_goal_rate``, a target moving at 30 mm/s; the ratio to the step without it is printed);
and a replayed servo run (q and the features change every cycle, a
camera at a third of the loop rate holds each frame for two cycles), gate off and on.
Each round times every case once, ``--steps`` calls each, so that a load change on the
machine hits all cases alike. Prints a Markdown table of the median and p99 [us], and
each median relative to pink's.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from constrained_servo import KinematicState, load_robot, make_controller


def grid_points(m: int, half: float = 0.04) -> np.ndarray:
    """m coplanar tool points on a square grid of side 2*half [m] (m = 4 is the corners)."""
    n = int(np.ceil(np.sqrt(m)))
    u = np.linspace(-half, half, n)
    return np.array([[x, y, 0.02] for x in u for y in u])[:m]


def pink_case(setup):
    """A closure running one pink step (FrameTask + PostureTask, daqp) on the Panda."""
    import pink
    import pinocchio as pin
    from pink.tasks import FrameTask, PostureTask

    data = setup.model.createData()
    configuration = pink.Configuration(setup.model, data, setup.q_start.copy())
    frame = FrameTask(setup.tool_frame, position_cost=1.0, orientation_cost=1.0)
    posture = PostureTask(cost=1e-3)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    frame.set_target(pin.SE3(kin.tool_rotation, kin.tool_position))
    posture.set_target(setup.q_rest)
    tasks = [frame, posture]
    q = setup.q_start.copy()

    def step() -> None:
        configuration.update(q)
        pink.solve_ik(configuration, tasks, setup.dt, solver="daqp")

    return step


#: The QP variants timed at the first m: (name, options).
QP_VARIANTS = (
    ("qp + posture, weighted", {"secondary": ["posture"], "priority": "weighted"}),
    ("qp + posture, strict", {"secondary": ["posture"], "priority": "strict"}),
    ("qp + visibility rows", {"visibility_margin": 10.0}),
    (
        "qp + posture, weighted + visibility rows",
        {"secondary": ["posture"], "priority": "weighted", "visibility_margin": 10.0},
    ),
)


def goal_rate(setup, s_goal: np.ndarray, speed: float = 0.03) -> np.ndarray:
    """The image velocity [px/s] of the goal of a target moving at ``speed`` [m/s] (a rigid
    motion: the rate keeps the epipolar constraint, as a tracked target's does)."""
    points = setup.rig.triangulate(s_goal)
    v, dt = speed * np.array([0.6, 0.0, 0.8]), 1e-4
    return (setup.rig.features(points + v * dt) - s_goal) / dt


def controller_case(
    setup,
    m: int | None,
    law: str,
    accelerate: str,
    qp: dict | None = None,
    gate: bool = False,
    rate: bool = False,
):
    """A closure running one ``controller.compute`` with m points (None: the robot file's;
    ``rate``: with the goal's rate fed forward, ``s_goal_rate``), and its implementation."""
    if m is not None:
        setup = dataclasses.replace(setup, points_tool=grid_points(m))
    if law == "qp":
        qp = {"backend": "daqp", **(qp or {})}
    c = make_controller(setup, law, qp=qp, accelerate=accelerate, gate=gate)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    q = setup.q_start.copy()
    kin.update(q)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    s += np.random.default_rng(0).normal(0, 0.05, s.size)
    s_goal_rate = goal_rate(setup, s_goal) if rate else None

    def step() -> None:
        c.compute(q, s, s_goal, now=0.0, s_goal_rate=s_goal_rate)

    return step, c.implementation


def replay_case(setup, m: int, law: str, gate: bool, cycles: int = 90):
    """A closure replaying a servo run (q and features change; each camera frame is held for
    two cycles), back and forth so that the motion never jumps; and the implementation."""
    setup = dataclasses.replace(setup, points_tool=grid_points(m))
    qp = {"backend": "daqp"} if law == "qp" else None
    run = make_controller(setup, law, qp=qp, accelerate="compiled")
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    rng = np.random.default_rng(1)
    q, s, seq = setup.q_start.copy(), None, []
    for k in range(cycles):
        kin.update(q)
        if k % 3 == 0 or s is None:
            s = setup.rig.features(kin.points_world(setup.points_tool))
            s = s + rng.normal(0, 0.05, s.size)
        seq.append((q.copy(), s.copy()))
        q = kin.integrate(q, run.compute(q, s, s_goal, now=k * setup.dt).qdot, setup.dt)
    seq += seq[-2:0:-1]  # and back
    c = make_controller(setup, law, qp=qp, accelerate="compiled", gate=gate)
    state = {"k": 0}

    def step() -> None:
        k = state["k"]
        qk, sk = seq[k]
        c.compute(qk, sk, s_goal, now=k * setup.dt)
        state["k"] = (k + 1) % len(seq)

    return step, c.implementation


def timed(fn, steps: int) -> np.ndarray:
    """Per-call times [ns] of ``steps`` calls."""
    out = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(steps):
        t0 = clock()
        fn()
        out[k] = clock() - t0
    return out


def robot_cases(setup, points: list[int]) -> dict:
    """The timed cases of one robot, keyed (robot: step, m); pink's step on models with
    nq == nv only (the reference of the table)."""
    r = setup.name
    cases = {}
    if setup.model.nq == setup.model.nv:
        cases[(f"{r}: pink FrameTask+PostureTask, daqp", 0)] = pink_case(setup)
    for m in points:
        for law, acc, gate in (
            ("constrained", "numpy", False),
            ("constrained", "compiled", False),
            ("constrained", "compiled", True),
            ("qp", "compiled", False),
            ("qp", "compiled", True),
        ):
            fn, impl = controller_case(setup, m, law, acc, gate=gate)
            cases[(f"{r}: {law}, {impl}{', gate on' if gate else ''}", m)] = fn
    m0 = points[0]
    for law in ("constrained", "qp"):  # issue 25: the goal's rate fed forward in the C call
        fn, impl = controller_case(setup, m0, law, "compiled", rate=True)
        cases[(f"{r}: {law}, {impl}, with s_goal_rate", m0)] = fn
    for name, opts in QP_VARIANTS:
        for acc in ("numpy", "compiled"):
            fn, impl = controller_case(setup, m0, "qp", acc, opts)
            cases[(f"{r}: {name}, {impl}", m0)] = fn
    for law in ("constrained", "qp"):
        for gate in (False, True):
            fn, impl = replay_case(setup, m0, law, gate)
            cases[(f"{r}: {law}, {impl}, replayed run, gate {'on' if gate else 'off'}", m0)] = fn
    return cases


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=500, help="calls per case and round")
    parser.add_argument("--points", type=int, nargs="+", default=[4, 16, 50, 200, 500])
    parser.add_argument(
        "--robot",
        nargs="+",
        default=["panda"],
        help="robot names or files, timed in the same interleaved rounds (the Panda's pink "
        "step is the reference of the last column)",
    )
    args = parser.parse_args(argv)
    setups = [load_robot(r) for r in args.robot]
    if setups[0].model.nq != setups[0].model.nv:
        setups.insert(0, load_robot("panda"))  # pink's reference needs nq == nv
    cases: dict = {}
    for setup in setups:
        cases.update(robot_cases(setup, args.points))
    for fn in cases.values():  # warm-up
        timed(fn, 200)
    times: dict = {k: [] for k in cases}
    for _ in range(args.rounds):
        for key, fn in cases.items():
            times[key].append(timed(fn, args.steps))
    pink_med = float(np.median(np.concatenate(times[next(iter(cases))])))
    robots = ", ".join(s.name for s in setups)
    print(f"\nOne step on {robots}, {args.rounds} interleaved rounds x {args.steps} calls:\n")
    print("| step | points m | median [us] | p99 [us] | median / pink's |")
    print("|---|---|---|---|---|")
    medians = {}
    for (name, m), t in times.items():
        t = np.concatenate(t) / 1e3
        med = medians[name, m] = float(np.median(t))
        print(
            f"| {name} | {m or '-'} | {med:.1f} | {np.percentile(t, 99):.1f} | "
            f"{med / (pink_med / 1e3):.2f} |"
        )
    ratios = gate_ratios(medians)
    if ratios:
        print("\nGate on / gate off (median; issue 24: at most 1.2):\n")
        for (name, m), r in ratios.items():
            print(f"- {name}, m = {m}: {r:.2f}")
    ratios = rate_ratios(medians)
    if ratios:
        print("\nWith s_goal_rate / without (median; issue 25: about 1.1):\n")
        for (name, m), r in ratios.items():
            print(f"- {name}, m = {m}: {r:.2f}")


def gate_ratios(medians: dict) -> dict:
    """Each gate-on case's median over its gate-off twin's, keyed (name without the gate, m)."""
    out = {}
    for (name, m), med in medians.items():
        if name.endswith(", gate on"):
            base = name[: -len(", gate on")]
            off = medians.get((base, m), medians.get((f"{base}, gate off", m)))
            if off:
                out[base, m] = med / off
    return out


def rate_ratios(medians: dict) -> dict:
    """Each with-rate case's median over its twin's without the rate, keyed (name, m)."""
    out = {}
    for (name, m), med in medians.items():
        if name.endswith(", with s_goal_rate"):
            base = name[: -len(", with s_goal_rate")]
            off = medians.get((base, m))
            if off:
                out[base, m] = med / off
    return out


if __name__ == "__main__":
    main()
