"""bin/compare's loop end to end at a tiny budget: every system trained by train_and_evaluate,
evaluated plain and with OccAug, timed, compare.md written; finished rows are not re-run."""

import json
import os

import pytest

from compose_jax import compare
from compose_jax.compare import runner
from compose_jax.train.config import apply_variants, base_config

BUDGET = dict(steps=2, batch_size=2, seed=0, num_frames=2, speed_batch=2)
# The two systems whose runs hold every moving part: AG-Pose on the complete-input oracle's data
# and the separate cascade (stage 1 = ComPose's completion alone, exported, then frozen in front
# of AG-Pose). ComPose and the joint cascade train through the same train_and_evaluate (their
# configs: test_compare_configs; their training: tests/train, tests/models/test_two_stage.py);
# all five at once cost ~8 min of compilation on 2 cores, over the suite's budget.
SYSTEMS = ("oracle", "two_stage_separate")


def _base():
    c = apply_variants(base_config(), "depth,runlocal")
    c.data.val_frames, c.train.eval_every, c.train.plot_every = 1, 0, 0
    c.train.progress, c.num_devices = False, 1
    return c


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("compare"))
    rows = compare.run_comparison(out, _base(), progress=False, systems=SYSTEMS, **BUDGET)
    return out, rows


def test_every_system_is_trained_scored_and_timed(first_run):
    out, rows = first_run
    assert list(rows) == list(SYSTEMS)
    for name, row in rows.items():
        assert row["budget"]["steps"] == 2 and row["step"] == 2, name
        assert set(compare.report.FIG2_COLUMNS) <= set(row["plain"]), name
        assert set(row["occaug"]) == set(row["plain"]), name
        assert set(row["speed"]["instances_per_s"]) == {"1", "2"}, name
        assert all(v > 0 for v in row["speed"]["instances_per_s"].values()), name
        with open(os.path.join(out, "rows", f"{name}.json")) as f:
            assert json.load(f) == row
    # the separate system trained its frozen stage 1 first and fed it to AG-Pose
    stages = [s["stage"] for s in rows["two_stage_separate"]["training"]]
    assert stages == ["two_stage_stage1", "two_stage_separate"]
    assert os.path.isfile(os.path.join(out, "two_stage_stage1", runner.STAGE1_WEIGHTS))
    with open(os.path.join(out, "oracle", "config.json")) as f:
        assert json.load(f)["data"]["input_cloud"] == "complete"
    text = open(os.path.join(out, "compare.md")).read()
    assert "## Fig. 2" in text and "## Tab. 4" in text
    # seven claim sentences; those that need an unmeasured system say so instead of a verdict
    verdicts = text.count("holds here") + text.count("does not hold here")
    assert verdicts + text.count("not measured") == 7 and text.count("not measured") >= 1
    assert os.path.getsize(os.path.join(out, "compare_fig2.png")) > 5000


def test_finished_rows_are_not_rerun(first_run, tmp_path, monkeypatch):
    out, rows = first_run

    def refuse(*args, **kwargs):
        raise AssertionError("a finished system was trained again")

    monkeypatch.setattr(runner, "run_system", refuse)
    assert compare.run_comparison(out, _base(), progress=False, systems=SYSTEMS, **BUDGET) == rows
    # a fresh folder continues from committed rows of the same budget
    fresh = str(tmp_path / "fresh")
    again = compare.run_comparison(
        fresh, _base(), progress=False, results_from=out, systems=SYSTEMS, **BUDGET
    )
    assert again == rows and os.path.isfile(os.path.join(fresh, "compare.md"))
    # one system at a time: the report still holds every finished row of the budget
    one = compare.run_comparison(
        str(tmp_path / "one"),
        _base(),
        progress=False,
        results_from=out,
        systems=("oracle",),
        **BUDGET,
    )
    assert list(one) == ["oracle", "two_stage_separate"] and one == rows
    text = open(os.path.join(tmp_path / "one", "compare.md")).read()
    assert "| AG-Pose + GT complete cloud (oracle) |" in text and "| Two-stage, separate |" in text
    # another budget is not taken from them
    with pytest.raises(AssertionError, match="trained again"):
        compare.run_comparison(fresh, _base(), progress=False, results_from=out,
                               systems=("oracle",), **(BUDGET | {"steps": 3}))  # fmt: skip

    # nor rows trained on another stream (the clutter stream here), at the same steps and batch
    def at_budget(c):
        return runner.with_budget(c, steps=BUDGET["steps"], batch_size=BUDGET["batch_size"],
                                  seed=BUDGET["seed"])  # fmt: skip

    assert runner.stream_id(at_budget(_base())) == rows["oracle"]["budget"]["data"]
    cluttered = _base()
    cluttered.data.clutter.distractors = (1, 2)
    assert runner.stream_id(at_budget(cluttered)) != rows["oracle"]["budget"]["data"]
    assert runner.stream_id(cluttered)["stream"] == "clutter"
    assert rows["oracle"]["budget"]["data"]["stream"] == "plain"
    with pytest.raises(AssertionError, match="trained again"):
        compare.run_comparison(str(tmp_path / "other"), cluttered, progress=False,
                               results_from=out, systems=("oracle",), **BUDGET)  # fmt: skip
    # the loader's worker count is not part of the stream
    more_workers = _base()
    more_workers.data.num_workers = 3
    assert runner.stream_id(at_budget(more_workers)) == rows["oracle"]["budget"]["data"]


def test_a_stage_stopped_early_is_not_scored(tmp_path, monkeypatch):
    # a SIGTERM makes train_and_evaluate return at the step it reached; bin/compare must not go
    # on to score that run under the full budget's name
    import types

    import compose_jax.train as train_mod

    monkeypatch.setattr(train_mod, "train_and_evaluate",
                        lambda config, workdir: types.SimpleNamespace(step=1))  # fmt: skip

    def refuse(*args, **kwargs):
        raise AssertionError("an unfinished run was evaluated")

    monkeypatch.setattr(runner, "evaluate_row", refuse)
    with pytest.raises(runner.UnfinishedStage, match="oracle: stage oracle stopped at step 1 of 2"):
        compare.run_comparison(str(tmp_path), _base(), progress=False, systems=("oracle",),
                               **BUDGET)  # fmt: skip
    assert not os.path.exists(tmp_path / "rows" / "oracle.json")


def test_unknown_system_and_rgbd_base_are_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown"):
        compare.run_comparison(str(tmp_path), _base(), systems=("posenet",), **BUDGET)
    rgbd = apply_variants(base_config(), "rgbd,runlocal")
    with pytest.raises(ValueError, match="depth-only"):
        compare.run_comparison(str(tmp_path), rgbd, **BUDGET)
