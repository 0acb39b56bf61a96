"""The stage table (frx/pipeline.py) is the one description of the pipeline: the CLI's
commands, `frx status`'s rows and the backward / reproduce plans all come from it."""

import inspect

from frx import pipeline
from frx.cli import app
from frx.stages import status


def test_every_stage_is_a_command_with_a_run_function_in_frx_stages():
    commands = {c.name for c in app.registered_commands}
    assert commands == set(pipeline.STAGES) | {"status", "backward", "reproduce"}
    for s in pipeline.STAGES.values():
        assert s.run.startswith("frx.stages."), s.run
        fn = s.function()
        assert callable(fn) and len(inspect.signature(fn).parameters) == 1, s.name


def test_status_rows_are_the_tracked_stages_of_the_graph(tmp_path):
    rows = status.rows(tmp_path)
    assert [r["path"] for r in rows] == [n.rel for n in pipeline.graph()]
    assert {n.stage for n in pipeline.graph()} == {s.name for s in pipeline.STAGES.values() if s.tracked}
    assert all(r["state"] == "missing" for r in rows)


def test_every_input_is_made_by_a_stage_of_the_graph(tmp_path):
    from frx import config

    made = {n.rel for n in pipeline.graph()}
    for node in pipeline.graph():
        over = [f"run_dir={tmp_path}", "scale=smoke"] + ([f"phase={node.k}"] if node.k else []) \
            + ([f"reward={node.reward}"] if node.reward else [])
        job = pipeline.Job(pipeline.STAGES[node.stage], config.load("wrench", over))
        assert job.rel == node.rel
        for p in job.inputs:
            assert pipeline.owner(p, tmp_path) in made, (node, p)
            # ...and made upstream of it: the graph's order is a valid order to run it in.
            assert pipeline.graph().index(next(n for n in pipeline.graph()
                                               if n.rel == pipeline.owner(p, tmp_path))) \
                < pipeline.graph().index(node), (node, p)


def test_plans_come_from_the_graph():
    backward = pipeline.backward_plan()
    assert backward[:2] == [["collect-demos"], ["train-base"]]
    assert backward[2:] == [n.args() for n in pipeline.algorithm1()]
    reproduce = pipeline.reproduce_plan()
    assert reproduce[2] == ["train-residual", "--phase", "1,2,3", "reward=constant"]
    assert reproduce[4:-2] == backward[3:] and reproduce[-2:] == [["evaluate"], ["report"]]
    one_by_one = pipeline.reproduce_plan(grouped=False)
    assert one_by_one[2:5] == [["train-residual", "--phase", str(k), "reward=constant"] for k in (1, 2, 3)]
    assert one_by_one[5:] == reproduce[3:]
    assert {" ".join(a) for a in backward} <= {n.command for n in pipeline.graph()}
