"""benchmarks/plan_compare.py: trials paired by number, same-named policies or --pair A:B."""

import json
from pathlib import Path

import pytest

from build_helpers import benchmark_module


def _module():
    return benchmark_module("plan_compare")


def _write(folder: Path, outcomes: dict[str, list[float]], poses=None) -> Path:
    """A trials.jsonl of one record per trial and policy: robust quality as given, all collision
    free, trial t on object "o{t % 3}" and stable pose poses[t] (default 0)."""
    folder.mkdir()
    lines = []
    for policy, qualities in outcomes.items():
        for t, q in enumerate(qualities):
            lines.append(json.dumps({"trial": t, "policy": policy, "object": f"o{t % 3}",
                                     "pose_index": poses[t] if poses else 0,
                                     "collision_free": True, "robust_quality": q}))
    (folder / "trials.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_pairs_two_policies_of_one_evaluation(tmp_path, capsys):
    pc = _module()
    # rank50 holds trials 0-3, rank100 trials 2-5 (threshold 0.002): +2 -2 of 6, difference 0
    folder = _write(tmp_path / "e", {"rank50": [.003, .003, .003, .003, 0, 0],
                                     "rank100": [0, 0, .003, .003, .003, .003]})
    base = other = pc.trials(folder)
    r = pc.compare(base, other, "rank50", 0.002, "rank100")
    assert (r["policy"], r["trials"], r["gained"], r["lost"]) == ("rank50:rank100", 6, 2, 2)
    assert r["base"] == pytest.approx(4 / 6) and r["other"] == pytest.approx(4 / 6)
    assert r["difference"] == 0
    # the paired sd of differences +-1, 0: sqrt(4/5); the interval is +-1.96 sd / sqrt(6)
    half = 1.96 * (4 / 5) ** 0.5 / 6 ** 0.5
    assert r["interval"] == pytest.approx((-half, half))
    pc.main([str(folder), str(folder), "--pair", "rank50:rank100"])
    assert "rank50:rank100" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="joined by a colon"):
        pc.main([str(folder), str(folder), "--pair", "rank50"])


def test_same_named_policies_and_a_threshold(tmp_path):
    pc = _module()
    base = pc.trials(_write(tmp_path / "a", {"cem": [.001, .001, .003]}))
    other = pc.trials(_write(tmp_path / "b", {"cem": [.003, .003, .003]}))
    r = pc.compare(base, other, "cem", 0.002)
    assert (r["gained"], r["lost"]) == (2, 0) and r["difference"] == pytest.approx(2 / 3)
    # at a threshold under every quality both succeed everywhere
    assert pc.compare(base, other, "cem", 0.0005)["difference"] == 0


def test_refuses_evaluations_on_other_scenes(tmp_path):
    pc = _module()
    base = pc.trials(_write(tmp_path / "a", {"cem": [.003, .003]}))
    other = pc.trials(_write(tmp_path / "b", {"cem": [.003, .003]}, poses=[0, 1]))
    with pytest.raises(SystemExit, match="trial 1: the two evaluations planned on other scenes"):
        pc.compare(base, other, "cem", 0.002)
    with pytest.raises(SystemExit, match="policy cem against fast: no trial"):
        pc.compare(base, other, "cem", 0.002, "fast")


def test_plan_table_puts_folders_side_by_side_with_the_gap_to_the_oracle(tmp_path, capsys):
    pt = benchmark_module("plan_table")

    def stats(successes, trials=4):
        return {"trials": trials, "success_rate": successes / trials, "ci95": [0.1, 0.9]}

    for name, policies in {"a": {"cem": {**stats(2), "mean_seconds": 0.5}, "random": stats(4),
                                 "oracle": stats(3)},
                           "b": {"rank50": stats(1)}}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "eval.json").write_text(json.dumps({"policies": policies}))
    pt.main([f"first={tmp_path / 'a'}", str(tmp_path / "b")])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| evaluation | trials | `cem` | `random` | `oracle` | `rank50` | best - oracle |"
    # the best policy other than random and the oracle itself: cem, 50% against 75%
    assert lines[2] == ("| first | 4 | 50.0% [10.0%-90.0%] | 100.0% [10.0%-90.0%] | "
                        "75.0% [10.0%-90.0%] |  | -25.0 pts |")
    assert lines[3] == "| b | 4 |  |  |  | 25.0% [10.0%-90.0%] |  |"
    assert "| first | 0.50 |  |  |  |" in lines
    with pytest.raises(SystemExit, match="eval.json: no such file"):
        pt.main([str(tmp_path / "missing")])


def test_pools_evaluations_of_other_seeds_folder_by_folder(tmp_path, capsys):
    pc = _module()
    a0 = _write(tmp_path / "a0", {"fast": [.003, 0, 0]})
    a1 = _write(tmp_path / "a1", {"fast": [0, 0, 0]})
    b0 = _write(tmp_path / "b0", {"fast": [.003, .003, 0]})
    b1 = _write(tmp_path / "b1", {"fast": [.003, 0, .003]})
    for folder, seed in ((a0, 0), (a1, 1), (b0, 0), (b1, 1)):
        (folder / "settings.json").write_text(json.dumps({"config": {"seed": seed}}))
    r = pc.compare(pc.trials(f"{a0},{a1}"), pc.trials(f"{b0},{b1}"), "fast", 0.002)
    # 6 paired trials: base 1 success, other 4; gained 3 (trial 1 of the first, 0 and 2 of the second)
    assert (r["trials"], r["gained"], r["lost"]) == (6, 3, 0)
    assert r["base"] == pytest.approx(1 / 6) and r["other"] == pytest.approx(4 / 6)
    pc.main([f"{a0},{a1}", f"{b0},{b1}"])
    assert " 6 " in capsys.readouterr().out
    with pytest.raises(SystemExit, match="other numbers of folders"):
        pc.main([f"{a0},{a1}", str(b0)])
    (a1 / "settings.json").write_text(json.dumps({"config": {"seed": 0}}))
    with pytest.raises(SystemExit, match="both evaluated with seed 0"):
        pc.trials(f"{a0},{a1}")
    # the second folder's scenes are checked as the first's, and named by their folder
    (a1 / "settings.json").write_text(json.dumps({"config": {"seed": 1}}))
    b2 = _write(tmp_path / "b2", {"fast": [.003, 0, 0]}, poses=[0, 1, 0])
    with pytest.raises(SystemExit, match="trial 1 of folder 2: the two evaluations planned"):
        pc.compare(pc.trials(f"{a0},{a1}"), pc.trials(f"{b0},{b2}"), "fast", 0.002)


def test_plan_table_pools_a_comma_list_of_evaluations(tmp_path, capsys):
    pt = benchmark_module("plan_table")
    for name, (k, n, sec) in {"s0": (3, 4, 0.5), "s1": (1, 4, 1.5)}.items():
        (tmp_path / name).mkdir()
        stats = {"trials": n, "successes": k, "success_rate": k / n, "ci95": [0, 1],
                 "mean_seconds": sec}
        # only the first folder has an oracle: the pooled row leaves it out
        policies = {"fast": stats, **({"oracle": stats} if name == "s0" else {})}
        (tmp_path / name / "eval.json").write_text(json.dumps({"policies": policies}))
    pt.main([f"both={tmp_path / 's0'},{tmp_path / 's1'}"])
    lines = capsys.readouterr().out.splitlines()
    # 4 of 8 trials, the Wilson interval of 4/8, the seconds' mean over the 8 trials
    lo, hi = pt.wilson_interval(4, 8)
    assert lines[0] == "| evaluation | trials | `fast` | best - oracle |"
    assert lines[2] == f"| both | 8 | 50.0% [{lo:.1%}-{hi:.1%}] |  |"
    assert "| both | 1.00 |" in lines
    for name in ("s0", "s1"):
        (tmp_path / name / "settings.json").write_text(json.dumps({"config": {"seed": 0}}))
    with pytest.raises(SystemExit, match="both evaluated with seed 0"):
        pt.main([f"{tmp_path / 's0'},{tmp_path / 's1'}"])


def test_plan_table_chooses_the_policy_with_the_most_successes(tmp_path, capsys):
    pt = benchmark_module("plan_table")

    def result(**successes):
        return {"policies": {p: {"trials": 8, "successes": k} for p, k in successes.items()}}

    # the oracle and random are never chosen unless named; a tie goes to the policy named first
    assert pt.chosen(result(cem=5, fast=4, oracle=7, random=6)) == "cem"
    assert pt.chosen(result(cem=5, fast=5, rank50=5), ["fast", "cem", "rank50"]) == "fast"
    assert pt.chosen(result(cem=5, fast=5, rank50=6), ["fast", "cem", "rank50"]) == "rank50"
    assert pt.chosen(result(cem=5, rank50=5), ["fast", "cem", "rank50"]) == "cem"
    with pytest.raises(SystemExit, match="holds none of fast; give --policies"):
        pt.chosen(result(cem=5), ["fast"])
    (tmp_path / "val").mkdir()
    (tmp_path / "val" / "eval.json").write_text(json.dumps(result(cem=3, fast=4)))
    pt.main([str(tmp_path / "val"), "--choose", "--policies", "fast", "cem"])
    assert capsys.readouterr().out == "fast\n"
