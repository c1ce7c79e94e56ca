"""benchmarks/study.py end to end on its `test` budget (5 bundled meshes, 2 optimizer steps a
run, one held-out mesh): the steps, the JSON, and a study killed and resumed twice writing the
same study.json as one that ran through. No count or rate that depends on floating-point
kernels is asserted."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STUDY = [sys.executable, str(REPO / "benchmarks" / "study.py"), "--budget", "test",
         "--claims", "5,8,9"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _study(work: Path, *extra: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run([*STUDY, "--work", str(work), *extra], capture_output=True, text=True,
                          env=ENV, cwd=REPO)
    if check:
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return done


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("study") / "work"
    _study(work, "--ledger", str(work.parent / "ledger"))
    return work


@pytest.mark.orchestration
def test_the_study_runs_every_step_and_writes_its_json(finished):
    report = json.loads((finished / "study.json").read_text())
    steps = {p.stem for p in (finished / "steps").glob("*.json")}
    runs = set(report["runs"])
    assert {f"train-{r}" for r in runs} <= steps and "report" in steps
    assert {"gqcnn2-none-object-g8-i1-px32-default-s0", "improved-all-object-g8-i1-px32-default-s0",
            "improved-none-object-g8-i1-px32-fixed25-s0"} <= runs
    # claim 8: trained on fixed-25 labels, scored against the converged (default) labels
    fixed = report["runs"]["improved-none-object-g8-i1-px32-fixed25-s0"]
    assert fixed["spec"]["score_labels"] == "g8-i1-px32-default"
    assert [row["train_labels"] for row in report["tables"]["8"]] == ["fixed25", "default"]
    # every run records the precision it trained in (bf16 where the CPU runs it natively)
    assert {r["precision"] for r in report["runs"].values()} <= {"fp32", "bf16"}
    # every run records ECE before and after temperature scaling on both sides
    for row in report["calibration"]:
        assert {"val_ece", "val_ece_T", "val_ece_T_held_out", "test_ece", "test_ece_T",
                "test_ece_noise_floor", "test_bias", "test_bias_T",
                "temperature"} <= set(row)
    # the held-out mesh is planned on, and never trained on
    assert report["meshes"]["heldout"]["files"] == ["jenga.obj"]
    assert not (finished / "meshes" / "train" / "jenga.obj").exists()
    assert {p["run"] for p in report["planning"]} == {
        "gqcnn2-none-object-g8-i1-px32-default-s0", "improved-none-object-g8-i1-px32-default-s0",
        "improved-all-object-g8-i1-px32-default-s0"}
    assert {"oracle", "random", "rank50"} <= set(report["planning"][0]["policies"])
    # claim 9: GQ-CNN 2.0 trained on mesh grasps and on on-policy data, both planned on the
    # held-out mesh; the on-policy build holds image-sampled rows beside the mesh rows
    assert [row["train_data"] for row in report["planner"]] == ["mesh", "onpolicy"]
    assert all({"oracle", "rank50"} <= set(row["policies"]) for row in report["planner"])
    onpolicy = report["datasets"]["g8-i1-px32-default-onpolicy"]["totals"]["onpolicy"]
    assert onpolicy["image_datapoints"] > 0
    assert (report["runs"]["gqcnn2-none-object-g8-i1-px32-default-onpolicy-s0"]["rows"]["train"]
            > report["runs"]["gqcnn2-none-object-g8-i1-px32-default-s0"]["rows"]["train"])
    assert (finished / "figures" / "calibration.png").is_file()
    assert report["figures"]["calibration.png"]["test_rows"]
    status = _study(finished, "--status").stdout
    assert "0 left" in status and "estimated compute left: 0.00 h" in status


@pytest.mark.orchestration
def test_a_killed_and_resumed_study_writes_the_same_json(finished, tmp_path):
    work = tmp_path / "work"
    process = subprocess.Popen([*STUDY, "--work", str(work)], env=ENV, cwd=REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (work / "runs").is_dir():
        time.sleep(0.2)  # kill it in its first training run
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (work / "study.json").exists()
    _study(work, "--max-steps", "2")  # a second interruption, between steps
    left = _study(work, "--status").stdout
    assert "left (~" in left
    _study(work)
    assert (json.loads((work / "study.json").read_text())
            == json.loads((finished / "study.json").read_text()))


@pytest.mark.orchestration
def test_a_study_goes_on_from_its_ledger_on_an_empty_work_folder(finished, tmp_path):
    ledger = tmp_path / "ledger"
    shutil.copytree(finished.parent / "ledger", ledger)
    assert (ledger / "study.json").is_file() and (ledger / "figures" / "calibration.png").is_file()
    # the ledger lost one plan: the run it plans is trained again, every other run is taken
    run = "improved-all-object-g8-i1-px32-default-s0"
    (ledger / "steps" / f"plan-{run}.json").unlink()
    (ledger / "study.json").unlink()
    work = tmp_path / "work"
    status = _study(work, "--ledger", str(ledger), "--status").stdout
    left = {line.split()[0] for line in status.splitlines() if "left (~" in line}
    assert {f"train-{run}", f"plan-{run}", "report"} <= left
    assert not {name for name in left if name.startswith(("train-", "plan"))} - {
        f"train-{run}", f"plan-{run}"}
    partial = _study(work, "--ledger", str(ledger), "--report").stdout
    assert "holds claims 8, 9" in partial  # claim 5 waits for the lost plan
    report = json.loads((work / "study.json").read_text())
    assert report["complete_claims"] == ["8", "9"] and set(report["tables"]) == {"8", "9"}
    # a ledger whose dataset held one row more than the one made here: the build says so
    build = next((ledger / "steps").glob("build-*.json"))
    held = json.loads(build.read_text())
    held["result"]["totals"]["datapoints"] += 1
    build.write_text(json.dumps(held))
    went_on = _study(work, "--ledger", str(ledger)).stdout  # makes the meshes and data again,
    assert f"note: {build.stem} here holds" in went_on  # trains one run
    assert (json.loads((work / "study.json").read_text())
            == json.loads((finished / "study.json").read_text()))
    assert (json.loads((ledger / "study.json").read_text())
            == json.loads((finished / "study.json").read_text()))


def test_plans_and_refusals(tmp_path):
    plan = subprocess.run([sys.executable, str(REPO / "benchmarks" / "study.py"), "--work",
                           str(tmp_path / "cpu"), "--dry-run"], capture_output=True, text=True,
                          env=ENV, cwd=REPO)
    assert plan.returncode == 0, plan.stderr
    assert "build-g12-i1-px32-default" in plan.stdout and "train-improved-sym+multz-image" in plan.stdout
    # the cpu budget is sized by its data, not by a machine's rates: 4 epochs a run, 3 trials
    assert "4.0 epochs of the main dataset's training side" in plan.stdout
    assert "3 plan eval trials per held-out object" in plan.stdout
    # the first seed of every 32 px run before any second seed; then claim 1's later seeds
    # (its last run GQ-CNN 2.0's or the Improved one's, object split, seed 2) before claim 2's
    # and 3's; the 64 px runs last; each plan after its run
    listed = [line.split()[0] for line in plan.stdout.splitlines()
              if line.strip().startswith(("train-", "plan-"))]
    narrow = [name for name in listed if "-px64-" not in name]
    assert listed[len(narrow):] == [n for n in listed if "-px64-" in n] and len(narrow) < len(listed)
    seeds = [name.rsplit("-s", 1)[1] for name in narrow]
    assert {"0", "1", "2"} <= set(seeds) and seeds.index("1") > max(
        i for i, s in enumerate(seeds) if s == "0")
    claim_1_done = listed.index("train-improved-none-object-g12-i1-px32-default-s2")
    assert claim_1_done < listed.index("train-improved-all-image-g12-i1-px32-default-s1")
    assert claim_1_done < listed.index("train-improved-sym+mult-image-g12-i1-px32-default-s1")
    for i, name in enumerate(listed):
        if name.startswith("plan-"):
            assert "train-" + name[len("plan-"):] in listed[:i]
    hours = float(plan.stdout.split("estimated compute left: ")[1].split(" h")[0])
    assert hours > 1.0
    inside = _study(REPO / "runs" / "study", check=False)
    assert inside.returncode == 2 and "inside the checkout" in inside.stderr
    _study(tmp_path / "t", "--max-steps", "1")
    other = subprocess.run([*STUDY[:-1], "8,9", "--work", str(tmp_path / "t")], capture_output=True,
                           text=True, env=ENV, cwd=REPO)
    assert other.returncode == 2 and "another --budget or --claims" in other.stderr
    more = subprocess.run([*STUDY[:-1], "1,5,8,9", "--work", str(tmp_path / "t"), "--status"],
                          capture_output=True, text=True, env=ENV, cwd=REPO)
    assert more.returncode == 0 and "1 of" in more.stdout  # claims may be added; done stays done


def test_steps_left_are_estimated_by_the_done_steps_they_are_like(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from types import SimpleNamespace

    from study import Step, estimated_from_ledger, write_step

    study = SimpleNamespace(work=tmp_path, ledger=None)
    (tmp_path / "steps").mkdir()
    nothing = dict(action=lambda: {})
    steps = [Step("train-a-s0", "train", 100.0, like="gqcnn2-d", **nothing),
             Step("train-a-s1", "train", 100.0, like="gqcnn2-d", **nothing),
             Step("train-a-s2", "train", 100.0, like="gqcnn2-d", **nothing),
             Step("train-b-s0", "train", 100.0, like="gqcnn2-d", **nothing),
             Step("train-c-s0", "train", 500.0, like="improved-d", **nothing),
             Step("plan-a-s0", "plan", 70.0, like="gqcnn2-32-rank50", **nothing)]
    for name, seconds in (("train-a-s0", 40.0), ("train-a-s1", 60.0), ("train-a-s2", 90.0)):
        write_step(study, name, {}, seconds)
    estimated = estimated_from_ledger(study, steps)
    got = {s.name: s.estimate_s for s in estimated}
    # the gqcnn2 run left takes the median of the three done; nothing done is like the others
    assert got == {"train-a-s0": 100.0, "train-a-s1": 100.0, "train-a-s2": 100.0,
                   "train-b-s0": 60.0, "train-c-s0": 500.0, "plan-a-s0": 70.0}
    # the estimate by this machine's rates is kept beside the one taken from the done steps
    assert {s.name: s.rated_s for s in estimated if s.rated_s is not None} == {"train-b-s0": 100.0}


def test_claims_6_to_8_run_one_seed_only_where_the_first_seed_shows_a_large_effect(tmp_path,
                                                                                  monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from study import BUDGETS, Study, decide_seeds, design, one_seed_claims, write_step

    study = Study(tmp_path, BUDGETS["cpu"], ("1", "2", "3", "6", "7", "8"))
    (tmp_path / "steps").mkdir()

    def done(run: str, accuracy: float) -> None:
        write_step(study, f"train-{run}", {"test": {"accuracy": accuracy}}, 1.0)

    table_runs = list(dict.fromkeys(r for c in design(study.budget, ("1", "2", "3"))
                                    for r in c.runs))
    first, second = ([r for r in table_runs if r.seed == s] for s in (0, 1))
    for run in first:
        done(run.name, 0.78)  # improved-none-object-...-s0 among them: claims 7 and 8's base
    done("improved-none-object-g12-i1-px64-default-s0", 0.82)  # claim 7: +4 points
    done("improved-none-object-g12-i1-px32-fixed25-s0", 0.77)  # claim 8: +1 point
    assert decide_seeds(study) == {}  # no seed sd yet
    for run in second[:-1]:  # two seeds 1.41 points apart: a seed sd of 1 point in every cell
        done(run.name, 0.78 + 0.01 * 2 ** 0.5)
    assert decide_seeds(study) == {}  # not before every cell of claims 1 to 3 has two seeds
    done(second[-1].name, 0.78 + 0.01 * 2 ** 0.5)
    decisions = decide_seeds(study)
    # the threshold is 2 sqrt(2) x the pooled sd (2.8 points), above the 2 points; one
    # degree of freedom per distinct cell (claim 2's no-aug cells are claim 1's Improved ones)
    assert decisions["7"]["seeds"] == 1 and decisions["8"]["seeds"] == 3
    assert abs(decisions["7"]["threshold"] - 2 * 2 ** 0.5 * 0.01) < 1e-9
    assert decisions["7"]["seed_sd_dof"] == len(second) == 11
    assert "6" not in decisions and one_seed_claims(study) == {"7"}
    cells = {c.claim: c for c in design(study.budget, study.claims, one_seed_claims(study))
             if c.row.get("px") == 64 or c.row.get("train_labels") == "fixed25"}
    assert [r.seed for r in cells["7"].runs] == [0] and [r.seed for r in cells["8"].runs] == [0, 1, 2]
    # a decision stands however the pooled sd moves afterwards
    done(second[0].name, 0.60)
    assert decide_seeds(study)["7"] == decisions["7"]


def test_verdicts_follow_their_fixed_rules_on_known_differences(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from study_report import _differences, _verdicts

    def row(accuracy, sd=0.005, ece=0.05, chosen=(400, 400, 400), **keys):
        n = len(chosen) if sd is not None else 1
        return dict(keys, test_accuracy={"mean": accuracy, "sd": sd, "n": n},
                    test_ece={"mean": ece, "sd": sd, "n": n}, chosen_step=list(chosen)[:n],
                    steps=444)

    tables = {
        "1": [row(0.80, arch="improved", split="image"), row(0.76, arch="gqcnn2", split="image"),
              row(0.770, sd=0.003, arch="improved", split="pose"),
              row(0.765, sd=0.003, arch="gqcnn2", split="pose"),
              row(0.80, arch="improved", split="object"), row(0.75, arch="gqcnn2", split="object")],
        "2": [row(0.79, aug="none", split="image", chosen=(444, 440, 300)),
              row(0.77, aug="all", split="image", ece=0.03),
              row(0.77, aug="none", split="pose", chosen=(444, 444, 420)),
              row(0.76, aug="all", split="pose")],
        "3": [row(0.78, sd=None, aug="sym,multz"), row(0.77, sd=None, aug="sym,mult")],
    }
    got = {k: v["verdict"] for k, v in _verdicts(_differences(tables), tables).items()}
    assert got["1: improved - gqcnn2, image"] == "reproduced"  # +4 points, interval above 0
    assert got["1: improved - gqcnn2, pose"] == "reproduced"  # +0.5, interval inside +-2
    assert got["1: improved - gqcnn2, object"] == "not reproduced"  # +5, outside +-2
    assert got["2: all - none, image"] == "reproduced"  # -2, the paper's "costs a little"
    # -1 where the paper has +1.5, while 5 of the 6 no-augmentation runs were still learning
    assert got["2: all - none, pose"].startswith("not testable at this budget (5 of 6")
    assert got["3: sym,multz - sym,mult, image"] == "inconclusive (one seed)"
    assert got["4: ECE all - none, image"] == "reproduced"  # 0.03 against 0.05


def test_claim_5s_rank_correlation_gives_ties_their_mean_rank_and_no_order_no_figure(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from study_report import _rank_correlation

    assert _rank_correlation([0.5, 0.5, 0.5], [0.4, 0.5, 0.6]) is None  # one side constant
    assert _rank_correlation([0.7, 0.8], [0.4, 0.5]) is None  # under 3 pairs
    # accuracy ranks 1 2 3 4 against success ranks 1 2.5 2.5 4: rho = 4.5 / sqrt(5 x 4.5)
    rho = _rank_correlation([0.70, 0.72, 0.74, 0.76], [0.40, 0.45, 0.45, 0.50])
    assert abs(rho - 4.5 / (5 * 4.5) ** 0.5) < 1e-12


def test_a_difference_of_two_arms_on_the_same_seeds_is_also_paired_seed_by_seed(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from study_report import _difference, _stats

    # the split moves both arms alike (0.74, 0.80, 0.77); the effect is +2, +1, +3 points
    a = {"seeds": [0, 1, 2], "test_accuracy": _stats([0.76, 0.81, 0.80])}
    b = {"seeds": [0, 1, 2], "test_accuracy": _stats([0.74, 0.80, 0.77])}
    d = _difference(a, b)
    assert abs(d["difference"] - 0.02) < 1e-12
    assert d["paired"]["dof"] == 2 and abs(d["paired"]["se"] - 0.01 / 3 ** 0.5) < 1e-12
    assert d["se"] > 2 * d["paired"]["se"]  # Welch keeps the split's spread in each arm
    assert _difference(a, dict(b, seeds=[0, 1, 3]))["paired"] is None  # other seeds: unpaired


def test_the_temperature_summary_counts_where_the_validation_temperature_helps_on_test(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    from study_report import _temperature_summary

    def run(ece, ece_t, loss, loss_t, val_rate, test_rate, bias):
        return {"test_ece": ece, "test_ece_T": ece_t, "test_loss": loss, "test_loss_T": loss_t,
                "val_positive_rate": val_rate, "test_positive_rate": test_rate,
                "test_bias": bias, "temperature": 1.1, "test_ece_noise_floor": 0.03}

    rows = [run(0.05, 0.04, 0.40, 0.39, 0.40, 0.40, 0.01),  # sides alike: T helps
            run(0.06, 0.05, 0.41, 0.40, 0.40, 0.42, 0.02),
            run(0.07, 0.09, 0.42, 0.43, 0.40, 0.48, 0.08)]  # rates 8 points apart: T hurts
    got = _temperature_summary(rows)
    assert (got["runs"], got["ece_lowered"], got["ece_raised"], got["nll_lowered"]) == (3, 2, 1, 2)
    assert abs(got["mean_ece_change"] - 0.0) < 1e-12
    assert got["ece_change_vs_rate_gap"] > 0.8 and got["test_ece_above_noise_floor"] == 3
    bands = got["by_temperature"]  # every run's T is 1.1: the band that holds it, inclusive
    assert bands["0.9 <= T <= 1.1"]["runs"] == 3 and bands["0.9 <= T <= 1.1"]["ece_lowered"] == 2
    assert bands["T > 1.1"] == {"runs": 0, "ece_lowered": 0, "mean_ece_change": None}
    rows[0]["temperature"], rows[2]["temperature"] = 1.4, 0.8
    bands = _temperature_summary(rows)["by_temperature"]
    assert bands["T > 1.1"]["runs"] == 1 and abs(bands["T > 1.1"]["mean_ece_change"] + 0.01) < 1e-12
    assert (bands["T < 0.9"]["runs"], bands["T < 0.9"]["ece_lowered"]) == (1, 0)
    assert abs(bands["T < 0.9"]["mean_ece_change"] - 0.02) < 1e-12
    assert _temperature_summary([]) is None
