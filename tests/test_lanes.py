"""`frx reproduce --overlap`: the steps off Algorithm 1's critical path run in a side lane,
beside the main lane, each only once every artifact it reads is finished; a side failure is
run again by the main lane, a main failure stops the side lane."""

import sys
import threading
import time

import pytest

from frx import config, pipeline
from frx.lanes import Lanes


def _reproduce(tmp_path):
    plan = pipeline.reproduce_plan()
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={tmp_path / 'run'}"])
    return plan, pipeline.plan_needs(plan, cfg)


def test_the_reproduce_plans_dependencies_follow_the_artifacts_each_stage_reads(tmp_path):
    plan, needs = _reproduce(tmp_path)
    at = {" ".join(a): i for i, a in enumerate(plan)}
    demos, base = at["collect-demos"], at["train-base"]
    const = at["train-residual --phase 1,2,3 reward=constant"]
    term2, term1 = at["collect-terminals --phase 2"], at["collect-terminals --phase 1"]
    fores2 = at["train-residual --phase 2 reward=foresight"]
    fit2, fit1 = at["fit-predictor --phase 2"], at["fit-predictor --phase 1"]
    first_eval, last_eval = [i for i, a in enumerate(plan) if a == ["evaluate"]]
    # The base's terminal states need the base alone; labels from pi_{k+1} need its residual.
    assert needs[term2] == needs[term1] == {demos, base}
    assert needs[at["label-rollouts --phase 2"]] == {base, const, term2}
    assert needs[at["label-rollouts --phase 1"]] == {base, fores2, term1}
    # The first evaluation: the bases and the constant residuals; the last: every policy and
    # predictor, and the first evaluation (the same artifact directory).
    assert needs[first_eval] == {demos, base, const}
    assert {const, fores2, at["train-residual --phase 1 reward=foresight"], fit2, fit1, first_eval} \
        <= needs[last_eval]
    assert pipeline.side_steps(plan) == {first_eval, term2, term1}
    assert all(j < i for i, n in enumerate(needs) for j in n)


def _fake_lanes(plan, needs, side, seconds, fail_side=(), fail_main=(), optional=(), host=()):
    """Lanes whose steps sleep `seconds[i]` and record when they ran and where."""
    log, lock, stopped = [], threading.Lock(), threading.Event()
    runs = {}

    def step(lane):
        def run(i):
            t = time.monotonic()
            end = t + seconds[i]
            while time.monotonic() < end and not (lane == "side" and stopped.is_set()):
                time.sleep(0.005)
            with lock:
                log.append((i, lane, t, time.monotonic()))
                runs[i] = runs.get(i, 0) + 1
            if lane == "side" and stopped.is_set():
                return 143
            fails = {*(("side", j) for j in fail_side), *(("main", j) for j in fail_main)}
            return 1 if (lane, i) in fails else 0
        return run

    lanes = Lanes(plan, needs, side, step("main"), step("side"), stopped.set, set(optional), host=set(host))
    return lanes, log, runs


def test_side_steps_run_beside_the_main_lane_and_never_before_what_they_read(tmp_path):
    plan, needs = _reproduce(tmp_path)
    side = pipeline.side_steps(plan)
    seconds = [0.05] * len(plan)
    const = plan.index(["train-residual", "--phase", "1,2,3", "reward=constant"])
    seconds[const] = 0.6  # the long constant-reward training the terminal states run beside
    for i in side:
        seconds[i] = 0.25
    lanes, log, runs = _fake_lanes(plan, needs, side, seconds)
    t0 = time.monotonic()
    assert lanes.run() == 0
    wall = time.monotonic() - t0
    spans = {i: (t, e) for i, _, t, e in log}
    assert set(spans) == set(range(len(plan))) and all(n == 1 for n in runs.values())
    assert {i for i, lane, *_ in log if lane == "side"} == side
    for i, n in enumerate(needs):  # nothing starts before every step it needs has finished
        assert all(spans[j][1] <= spans[i][0] for j in n), (plan[i], [plan[j] for j in n])
    # Both terminal collections ran while the constant residuals trained, so the lanes took
    # less than the steps' summed time by about their 0.5 s.
    term = [i for i in side if plan[i][0] == "collect-terminals"]
    assert all(spans[i][0] < spans[const][1] for i in term)
    assert wall < sum(seconds) - 0.4, (wall, sum(seconds))


def test_a_side_failure_is_run_again_by_the_main_lane_where_it_is_needed(tmp_path):
    plan, needs = _reproduce(tmp_path)
    side = pipeline.side_steps(plan)
    term2 = plan.index(["collect-terminals", "--phase", "2"])
    lanes, log, runs = _fake_lanes(plan, needs, side, [0.01] * len(plan), fail_side=[term2])
    assert lanes.run() == 0
    assert [lane for i, lane, *_ in log if i == term2] == ["side", "main"]
    label2 = plan.index(["label-rollouts", "--phase", "2"])
    main_term2 = next(e for i, lane, _, e in log if i == term2 and lane == "main")
    assert main_term2 <= next(t for i, _, t, _ in log if i == label2)
    assert all(runs[i] == 1 for i in range(len(plan)) if i != term2)


def test_a_main_failure_stops_the_side_lane_and_runs_nothing_after_it(tmp_path):
    plan, needs = _reproduce(tmp_path)
    side = pipeline.side_steps(plan)
    const = plan.index(["train-residual", "--phase", "1,2,3", "reward=constant"])
    seconds = [0.01] * len(plan)
    seconds[const] = 0.2
    term2 = plan.index(["collect-terminals", "--phase", "2"])
    seconds[term2] = 30.0  # in flight beside when the main lane fails: stopped, not waited for
    lanes, log, runs = _fake_lanes(plan, needs, side, seconds, fail_main=[const])
    t0 = time.monotonic()
    assert lanes.run() == 1
    assert time.monotonic() - t0 < 10.0
    assert max(i for i, lane, *_ in log if lane == "main") == const
    assert runs.get(term2) == 1 and not any(i > const and lane == "main" for i, lane, *_ in log)


def test_a_failed_side_process_is_reported_and_the_main_lane_runs_it(tmp_path, capsys):
    """The side lane's real process (a stage that refuses: its run directory does not exist)
    writes to the side log; the main lane then runs that step itself."""
    plan = [["collect-demos"], ["collect-terminals", "--phase", "2"], ["train-base"]]
    needs = [set(), {0}, {0}]
    ran = []
    log = tmp_path / "logs" / "side.log"
    over = ["scale=smoke", f"run_dir={tmp_path / 'absent'}"]

    def run_one(cmd):  # train-base takes a second: the side lane has its step in flight by then
        ran.append(cmd[:3])
        time.sleep(1.0 if cmd[0] == "train-base" else 0.0)
        return 0

    rc, times = pipeline.run_plan("reproduce", plan, "wrench", over, False, False, False, run_one,
                                  needs=needs, side_log=log)
    assert rc == 0
    assert ran[0] == ["collect-demos", "--config", "wrench"]
    assert ["collect-terminals", "--phase", "2"] in ran
    out = capsys.readouterr().out
    assert "beside the main lane: frx collect-terminals --phase 2 failed (exit 2" in out
    assert "does not exist" in log.read_text()
    assert sorted(s for s, _ in times).count("collect-terminals --phase 2") == 2


def test_side_processes_run_at_a_lower_cpu_priority_than_the_main_lane():
    """A side-lane command starts with side_prefix(): the process it starts runs SIDE_NICE
    niceness steps below this one (the main lane's), so it does not take the main lane's cores."""
    import os
    import subprocess

    prefix = pipeline.side_prefix()
    assert prefix, "no nice on this system: side processes would compete at the main lane's priority"
    out = subprocess.run([*prefix, sys.executable, "-c", "import os; print(os.nice(0))"],
                         capture_output=True, text=True, check=True).stdout
    assert int(out) == min(19, os.nice(0) + pipeline.SIDE_NICE)


@pytest.mark.parametrize("made", [False, True])
def test_evaluate_reads_only_finished_residuals(tmp_path, made):
    """A residual whose params exist but whose manifest does not (its stage is still writing,
    beside) is not one evaluate reads."""
    from frx import manifest

    run = tmp_path / "run"
    d = run / "residual" / "foresight" / "phase_2"
    (d / "params").mkdir(parents=True)
    if made:
        (d / manifest.NAME).write_text("{}")
    job = pipeline.Job(pipeline.STAGES["evaluate"], config.load("wrench", ["scale=smoke", f"run_dir={run}"]))
    assert (d / "params" in job.inputs) is made


def test_with_overlap_the_foresight_rows_from_later_phases_are_measured_beside_earlier_training(tmp_path):
    """`reproduce_plan(overlap=True)`: an evaluation after the phase-2 foresight residual (its
    INSERT- and ROTATE-first rows need nothing of phase 1) runs beside phase 1's stages."""
    plan = pipeline.reproduce_plan(overlap=True)
    others = lambda p: [a for a in p if a != ["evaluate"] and "--compile-only" not in a  # noqa: E731
                        and a[0] != "train-residual"]
    assert others(plan) == others(pipeline.reproduce_plan())
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={tmp_path / 'run'}"])
    needs = pipeline.plan_needs(plan, cfg)
    evals = [i for i, a in enumerate(plan) if a == ["evaluate"]]
    fores2 = plan.index(["train-residual", "--phase", "2", "reward=foresight"])
    fores1 = plan.index(["train-residual", "--phase", "1", "reward=foresight"])
    assert len(evals) == 3 and evals[1] == fores2 + 1
    assert fores2 in needs[evals[1]] and evals[0] in needs[evals[1]] and fores1 not in needs[evals[1]]
    assert evals[1] in needs[evals[2]] and fores1 in needs[evals[2]]
    assert {evals[0], evals[1]} <= pipeline.side_steps(plan) and evals[2] not in pipeline.side_steps(plan)


def test_with_overlap_every_residual_run_is_compiled_beside_train_base_before_it_trains(tmp_path):
    plan = pipeline.reproduce_plan(overlap=True)
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={tmp_path / 'run'}"])
    needs, side = pipeline.plan_needs(plan, cfg), pipeline.side_steps(plan)
    base = plan.index(["train-base"])
    fits_pre = []
    for stage in ("fit-predictor", "train-residual", "label-rollouts"):  # fits, PPO runs, labels' rollouts
        runs = [i for i, a in enumerate(plan) if a[0] == stage and "--compile-only" not in a]
        pre = [i for i, a in enumerate(plan) if a[0] == stage and "--compile-only" in a]
        assert [plan[i][:-1] for i in pre] == [plan[i] for i in runs]  # one each, in their order
        assert all(i < base and needs[i] == set() and i in side for i in pre)  # no input: from the start
        assert all(p in needs[r] for p, r in zip(pre, runs, strict=True))
        assert pipeline.step_outputs(plan[pre[0]]) == []
        fits_pre = fits_pre or pre
    labels_pre = pre
    # Every evaluation runs the same programs: one compile-only, which the first one waits for.
    evals = [i for i, a in enumerate(plan) if a == ["evaluate"]]
    eval_pre = [i for i, a in enumerate(plan) if a == ["evaluate", "--compile-only"]]
    assert len(eval_pre) == 1 and eval_pre[0] < base and needs[eval_pre[0]] == set() and eval_pre[0] in side
    assert [i for i, n in enumerate(needs) if eval_pre[0] in n] == evals[:1]
    pre = [i for i, a in enumerate(plan) if a[0] == "train-residual" and "--compile-only" in a]
    # The side lane takes its steps in the order the main lane needs them: the constant
    # residuals' programs first, each terminal collection before the labels that read it.
    # A side training's compile-only comes as early as that training is needed (it is needed
    # by no main step itself).
    order = Lanes(plan, needs, side, lambda i: 0, lambda i: 0)._side_order
    term2, term1 = (plan.index(["collect-terminals", "--phase", str(k)]) for k in (2, 1))
    const12 = plan.index(["train-residual", "--phase", "1,2", "reward=constant"])
    assert [plan[i][:3] for i in pre] == [["train-residual", "--phase", p] for p in ("3", "1,2", "2", "1")]
    assert order[:12] == [pre[0], labels_pre[0], term2, fits_pre[0], pre[2], labels_pre[1], term1,
                          fits_pre[1], pre[3], pre[1], eval_pre[0], const12]


def test_with_overlap_algorithm1_starts_after_the_last_phases_residual_alone(tmp_path):
    """With --overlap the last phase's constant residual trains alone in the main lane and the
    others' in the side lane: boundary 2's labels wait for phase 3's training only, and the
    first evaluation (which reads all three) for both."""
    plan = pipeline.reproduce_plan(overlap=True)
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={tmp_path / 'run'}"])
    needs, side = pipeline.plan_needs(plan, cfg), pipeline.side_steps(plan)
    at = {" ".join(a): i for i, a in enumerate(plan)}
    const3 = at["train-residual --phase 3 reward=constant"]
    const12 = at["train-residual --phase 1,2 reward=constant"]
    assert "train-residual --phase 1,2,3 reward=constant" not in at
    assert const3 not in side and const12 in side
    label2 = at["label-rollouts --phase 2"]
    assert const3 in needs[label2] and const12 not in needs[label2]
    first_eval = plan.index(["evaluate"])
    assert {const3, const12} <= needs[first_eval] and const12 in needs[plan.index(["report"]) - 1]
    # Timed: the side training (long) runs while the main lane goes on into Algorithm 1.
    seconds = [0.01] * len(plan)
    seconds[const3], seconds[const12] = 0.2, 0.6
    lanes, log, _ = _fake_lanes(plan, needs, side, seconds)
    assert lanes.run() == 0
    spans = {i: (t, e) for i, _, t, e in log}
    assert spans[label2][0] < spans[const12][1] and spans[const12][0] < spans[const3][1]
    for i, n in enumerate(needs):
        assert all(spans[j][1] <= spans[i][0] for j in n)
    # Without overlap (and on the CPU) the three stay one program.
    assert ["train-residual", "--phase", "1,2,3", "reward=constant"] in pipeline.reproduce_plan()


def test_the_evaluations_before_the_last_are_optional_side_steps(tmp_path):
    """Like the compile-only steps, the evaluations before the last are dropped, not waited for,
    where the main lane reaches the last evaluation before the side lane (busy with phases 1-2's
    training) has started them: the last one measures every row not yet kept (how dropping
    works: the test below)."""
    plan = pipeline.reproduce_plan(overlap=True)
    side = pipeline.side_steps(plan)
    evals = [i for i, a in enumerate(plan) if a == ["evaluate"]]
    compile_only = {i for i in side if "--compile-only" in plan[i]}
    assert pipeline.optional_steps(plan, side) == compile_only | set(evals[:2])
    assert evals[2] not in side and not pipeline.optional_steps(plan, set())


def test_the_main_lane_runs_a_side_step_it_needs_before_the_side_lane_starts_it():
    """Side lane busy with a long step: a step the main lane needs now is run by the main lane
    at once (not waited for), and an optional one (a compile-only) not yet started is dropped."""
    plan = [["demos"], ["long"], ["base"], ["terminals"], ["compile"], ["labels"], ["report"]]
    needs = [set(), {0}, {0}, {2}, {2}, {3, 4}, {1, 5}]
    side = {1, 3, 4}
    seconds = [0.01, 1.5, 0.3, 0.01, 0.01, 0.01, 0.01]  # base takes long enough for "long" to start
    lanes, log, runs = _fake_lanes(plan, needs, side, seconds, optional={4})
    t0 = time.monotonic()
    assert lanes.run() == 0
    where = {i: lane for i, lane, *_ in log}
    assert where == {0: "main", 1: "side", 2: "main", 3: "main", 5: "main", 6: "main"}
    assert lanes.state[4] == "dropped" and 4 not in runs
    labels_end = next(e for i, _, _, e in log if i == 5)
    assert labels_end - t0 < 1.0  # did not wait for the side lane's long step
    assert time.monotonic() - t0 < 1.5 + 1.0


def test_compiles_run_in_a_host_lane_of_their_own_in_the_order_their_stages_can_start(tmp_path):
    """The --compile-only steps take the host lane: each program compiles when its stage could
    otherwise start (the earlier phases' constant residual from train-base on: second, not last;
    the evaluations' last, since the first evaluation waits for that training, the longest step
    beside), and a compile runs while the side lane collects terminal states."""
    plan = pipeline.reproduce_plan(overlap=True)
    cfg = config.load("wrench", ["scale=smoke", f"run_dir={tmp_path / 'run'}"])
    needs, side = pipeline.plan_needs(plan, cfg), pipeline.side_steps(plan)
    host = pipeline.host_steps(plan, side)
    assert host == {i for i, a in enumerate(plan) if "--compile-only" in a} and host < side
    order = Lanes(plan, needs, side, lambda i: 0, lambda i: 0, host=host)._host_order
    assert [" ".join(plan[i][:4]) for i in order] == [
        "train-residual --phase 3 reward=constant", "train-residual --phase 1,2 reward=constant",
        "label-rollouts --phase 2 --compile-only", "fit-predictor --phase 2 --compile-only",
        "train-residual --phase 2 reward=foresight", "label-rollouts --phase 1 --compile-only",
        "fit-predictor --phase 1 --compile-only", "train-residual --phase 1 reward=foresight",
        "evaluate --compile-only"]
    seconds = [0.02] * len(plan)
    term2 = plan.index(["collect-terminals", "--phase", "2"])
    seconds[term2] = 0.4
    for i in host:
        seconds[i] = 0.1
    lanes, log, runs = _fake_lanes(plan, needs, side, seconds, host=host)
    assert lanes.run() == 0
    spans = {i: (t, e) for i, _, t, e in log}
    assert all(n == 1 for n in runs.values())
    for i, n in enumerate(needs):
        assert all(spans[j][1] <= spans[i][0] for j in n), (plan[i], [plan[j] for j in n])
    # Some compile ran while terminals were collected: two lanes beside the main lane.
    assert any(spans[i][0] < spans[term2][1] and spans[term2][0] < spans[i][1] for i in host)


def test_the_host_lane_shortens_the_modelled_paper_reproduce():
    """tools/lanes_timeline.py: the scheduler over the paper plan with per-stage seconds
    measured on an H200. One side lane leaves the main lane waiting at the end for the earlier
    phases' training and the evaluations beside; the host lane takes that wait away."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parents[1] / "tools"))
    import lanes_timeline

    one, _ = lanes_timeline.timeline(one_side=True, scale=0.002)
    two, log = lanes_timeline.timeline(scale=0.002)
    assert two < 0.88 * one, (one, two)
    at = {stage: (s, e) for stage, _, s, e in log}
    # The earlier phases' training starts before boundary 2's labels and ends before phase 1's
    # foresight run does, so the last evaluation waits for nothing beside.
    c12 = at["train-residual --phase 1,2 reward=constant"]
    assert c12[0] < at["label-rollouts --phase 2"][0]
    assert c12[1] < at["train-residual --phase 1 reward=foresight"][1]


def test_a_host_lane_process_writes_its_own_log(tmp_path, capsys):
    """A compile-only step runs as a process in the host lane with its output in the side log's
    `_compile` sibling (the side lane's processes run at the same time and write the side log);
    one that fails (here at once: a phase the task lacks) is dropped (the stage compiles its
    own), not run again."""
    plan = [["collect-demos"], ["label-rollouts", "--phase", "9", "--compile-only"],
            ["collect-terminals", "--phase", "2"], ["train-base"]]
    needs = [set(), set(), {0}, {0}]
    log = tmp_path / "logs" / "reproduce_side.log"
    over = ["scale=smoke", f"run_dir={tmp_path / 'absent'}"]

    def run_one(cmd):
        time.sleep(1.0 if cmd[0] == "train-base" else 0.0)
        return 0

    rc, times = pipeline.run_plan("reproduce", plan, "wrench", over, False, False, False, run_one,
                                  needs=needs, side_log=log)
    assert rc == 0
    compile_log = tmp_path / "logs" / "reproduce_side_compile.log"
    assert "label-rollouts --phase 9 --compile-only" in compile_log.read_text()
    assert "--compile-only" not in log.read_text() and "collect-terminals" in log.read_text()
    out = capsys.readouterr().out
    assert f"--compile-only (output: {compile_log})" in out
    assert f"--compile-only failed (exit 2; see {compile_log})" in out
    assert [s for s, _ in times].count("label-rollouts --phase 9 --compile-only") == 1


def test_the_main_lane_builds_its_next_training_beside_the_stage_before(tmp_path, monkeypatch):
    """frx.prebuild wired into `frx reproduce --overlap`'s main lane: once the host lane's
    compile of a main-lane training is done, that training's --compile-only runs in a worker
    thread of the main process while the stage before it runs, and the training starts after
    that build (never beside it). The side processes are stand-ins here (no subprocess)."""
    import subprocess
    import threading

    from frx import prebuild

    monkeypatch.setattr(prebuild.program_time, "quiet_for", lambda but=None: 1e9)

    class Done:  # a side process that finished at once
        def __init__(self, *a, **k):
            pass

        def wait(self):
            return 0

        def poll(self):
            return 0

    monkeypatch.setattr(subprocess, "Popen", Done)
    train = ["train-residual", "--phase", "3", "reward=constant"]
    plan = [["collect-demos"], [*train, "--compile-only"], ["train-base"], train, ["report"]]
    needs = [set(), set(), {0}, {1, 2}, {3}]
    main_thread, events = threading.get_ident(), []

    def run_one(cmd):
        me = (tuple(cmd), threading.get_ident() == main_thread, prebuild.building())
        events.append(("start", *me, time.monotonic()))
        time.sleep(0.6 if cmd[0] == "train-base" else 0.2)
        events.append(("end", *me, time.monotonic()))
        return 0

    rc, _ = pipeline.run_plan("reproduce", plan, "wrench", ["scale=smoke", f"run_dir={tmp_path}"], False,
                              False, False, run_one, needs=needs, side_log=tmp_path / "side.log")
    assert rc == 0
    builds = [e for e in events if "--compile-only" in e[1]]
    assert len(builds) == 2 and all(not e[2] and e[3] for e in builds)  # one build, in the worker
    (_, _, _, _, built_from), (_, _, _, _, built_to) = builds
    main = {(w, c[0]): t for w, c, in_main, _, t in events if in_main}
    assert set(main) == {(w, s) for w in ("start", "end") for s in ("collect-demos", "train-base",
                                                                     "train-residual", "report")}
    assert built_to <= main["start", "train-residual"]  # the training waited for its build
    assert built_from < main["end", "train-base"]  # which ran beside an earlier stage


def test_side_processes_share_the_gpu_and_take_an_sm_cap_where_one_is_asked_for(monkeypatch):
    """Side-lane processes never preallocate the GPU's memory (the main lane shares the card);
    FRX_SIDE_GPU_PERCENT caps their SMs under MPS (CUDA_MPS_ACTIVE_THREAD_PERCENTAGE); unset, no
    cap."""
    monkeypatch.delenv("FRX_SIDE_GPU_PERCENT", raising=False)
    monkeypatch.delenv("CUDA_MPS_ACTIVE_THREAD_PERCENTAGE", raising=False)
    env = pipeline.side_env()
    assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false" and "CUDA_MPS_ACTIVE_THREAD_PERCENTAGE" not in env
    monkeypatch.setenv("FRX_SIDE_GPU_PERCENT", "40")
    assert pipeline.side_env()["CUDA_MPS_ACTIVE_THREAD_PERCENTAGE"] == "40"


def test_the_plan_says_where_each_compile_runs_in_the_host_lane(tmp_path, capsys):
    """`frx reproduce --plan --overlap`: each compile-only step's place in the host lane's own
    order (the evaluations' last, though the plan lists it third)."""
    from frx.cli import run_cli

    assert run_cli(["reproduce", "--plan", "--overlap", "scale=smoke", f"run_dir={tmp_path / 'run'}"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if "--compile-only" in x]
    assert len(lines) == 9
    ev = next(x for x in lines if "frx evaluate --compile-only" in x)
    assert "(the host lane, 9 of 9, from the start)" in ev
    assert "(the host lane, 1 of 9, " in next(x for x in lines if "--phase 3 reward=constant" in x)
