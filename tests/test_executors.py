"""datagen/executors.py without a cluster: results in mesh order with a bounded window of objects
in flight, staged objects reused, and the flag errors (Ray missing, --address without ray)."""

from __future__ import annotations

import sys

import pytest

from datagen.build import BuildError, build_dataset
from datagen.config import from_dict
from datagen.executors import ObjectJob, check_executor, results_in_order
from datagen.manifest import ObjectSummary
from datagen.staging import write_staged


class RecordingExecutor:
    """Computes nothing: each job's "rows" are its index; records how many jobs are in flight."""

    def __init__(self, window: int):
        self.window = window
        self.in_flight: set[int] = set()
        self.most_in_flight = 0
        self.submitted: list[int] = []

    def submit(self, job):
        index = int(job.mesh.stem)
        self.in_flight.add(index)
        self.most_in_flight = max(self.most_in_flight, len(self.in_flight))
        self.submitted.append(index)
        return index

    def result(self, job, handle):
        self.in_flight.discard(handle)
        return ObjectSummary(name=job.mesh.stem, file=str(job.mesh)), {"index": handle}


def test_results_in_mesh_order_with_at_most_window_in_flight(tmp_path):
    jobs = [ObjectJob(tmp_path / f"{i}.obj", tmp_path / f"staged-{i}.h5") for i in range(10)]
    executor = RecordingExecutor(window=3)
    results = results_in_order(executor, jobs)
    first = next(results)
    # Reading one result submitted no more than the window (the generator is lazy).
    assert executor.submitted == [0, 1, 2, 3] and first[1] == {"index": 0}
    rest = list(results)
    assert [rows["index"] for _, rows in [first] + rest] == list(range(10))
    assert executor.most_in_flight == 3


def test_staged_objects_are_read_not_computed(tmp_path):
    jobs = [ObjectJob(tmp_path / f"{i}.obj", tmp_path / f"staged-{i}.h5") for i in range(4)]
    write_staged(jobs[1].staging, ObjectSummary(name="1", file="1.obj", reason="staged"), None)
    executor = RecordingExecutor(window=2)
    results = list(results_in_order(executor, jobs))
    assert executor.submitted == [0, 2, 3]
    assert results[1][0].reason == "staged" and results[1][1] is None


def test_missing_ray_is_one_sentence(monkeypatch, meshes, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(BuildError) as caught:
        build_dataset(meshes, tmp_path / "out", from_dict({}), executor="ray")
    assert "--executor ray" in str(caught.value)
    assert "pip install 'graspforge[ray]'" in str(caught.value)
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_executor_flags_that_do_not_fit():
    with pytest.raises(BuildError, match="--address"):
        check_executor("local", "127.0.0.1:6379", None)
    with pytest.raises(BuildError, match="--executor threads"):
        check_executor("threads", None, None)
    check_executor("local", None, 2)


def test_a_node_with_other_library_versions_is_refused(meshes, tmp_path):
    from datagen.executors import _ray_object, _software

    driver = {**_software(), "numpy": "0.0.1"}
    with pytest.raises(BuildError, match=r"numpy .* \(driver 0\.0\.1\)"):
        _ray_object("jenga.obj", (meshes / "jenga.obj").read_bytes(), str(meshes / "jenga.obj"),
                    from_dict({}), str(tmp_path / "staged.h5"), str(tmp_path / "token"), driver)
    assert not (tmp_path / "staged.h5").exists()


def test_an_executor_added_to_the_list_is_offered_checked_and_opened(monkeypatch, tmp_path):
    """EXECUTORS is the one list: the CLI's --executor choices, check_executor and
    open_executor all read it."""
    from datagen.cli import _parser
    from datagen.executors import EXECUTORS, LocalProcesses, open_executor

    class Inline(LocalProcesses):
        """Local processes under another name."""

    build = ["build", "--meshes", "m", "--out", "o", "--executor"]
    with pytest.raises(SystemExit):
        _parser().parse_args(build + ["inline"])
    monkeypatch.setitem(EXECUTORS, "inline", Inline)
    assert _parser().parse_args(build + ["inline"]).executor == "inline"
    check_executor("inline", None, 1)
    with pytest.raises(BuildError, match="--address"):
        check_executor("inline", "127.0.0.1:6379", None)
    runner = open_executor("inline", from_dict({}), tmp_path, 1)
    try:
        assert type(runner) is Inline and runner.window == 2
    finally:
        runner.close()
