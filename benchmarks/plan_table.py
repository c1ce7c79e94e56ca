"""`plan eval` folders side by side: one Markdown row a folder, one column a policy, each cell
the success rate with its 95% Wilson interval as `plan eval` wrote it in eval.json, and each
row's gap from its oracle where the folder has one; then the same table of mean seconds per
plan (each policy's `mean_seconds`: compare them only between evaluations run alike).

    python benchmarks/plan_table.py [LABEL=]EVAL_FOLDER ... [--policies cem fast rank50 ...]

A folder's label is its name unless given as LABEL=FOLDER. FOLDER may be a comma list of
evaluations of the same meshes at other `plan eval --seed`s: the row pools them, for each
policy that every one of them evaluated, successes and trials summed (its interval recomputed,
its seconds the trials' mean). Columns follow `--policies`, else
the order in which the folders first name them. The figures are the evaluations' own (success:
collision-free and robust quality above the threshold they were judged at); for trial-by-trial
differences between two folders use `benchmarks/plan_compare.py`.

With `--choose`, the script prints instead, a line a folder, the policy with the most successes
among `--policies` (default: each the folder evaluated but `random` and `oracle`), a tie to the
one named first: the choice on validation objects before the held-out ones are read
(scripts/planner_seeds.sh).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from plan.evaluate import wilson_interval  # noqa: E402
from plan_compare import refuse_repeated_seeds  # noqa: E402


def load(spec: str) -> tuple[str, dict]:
    label, sep, folders = spec.partition("=")
    paths = [Path(part) for part in (folders if sep else spec).split(",") if part]
    label = label if sep else ",".join(path.name for path in paths)
    refuse_repeated_seeds(paths)
    results = []
    for path in paths:
        result = path / "eval.json"
        if not result.is_file():
            raise SystemExit(f"{result}: no such file; give a folder whose `plan eval --out` has "
                             "finished (a resumed evaluation writes it at its end).")
        results.append(json.loads(result.read_text()))
    return label, results[0] if len(results) == 1 else pooled(results)


def pooled(results: list[dict]) -> dict:
    """One eval.json's `policies` from several: successes and trials summed per policy, for the
    policies every one of them evaluated."""
    common = set.intersection(*(set(result["policies"]) for result in results))
    policies: dict[str, dict] = {}
    for result in results:
        for policy, stats in result["policies"].items():
            if policy not in common:
                continue
            into = policies.setdefault(policy, {"trials": 0, "successes": 0, "seconds": 0.0,
                                                "timed": 0})
            into["trials"] += stats["trials"]
            into["successes"] += stats["successes"]
            if "mean_seconds" in stats:
                into["seconds"] += stats["mean_seconds"] * stats["trials"]
                into["timed"] += stats["trials"]
    out = {}
    for policy, into in policies.items():
        n, k = into["trials"], into["successes"]
        out[policy] = {"trials": n, "successes": k, "success_rate": k / n,
                       "ci95": list(wilson_interval(k, n))}
        if into["timed"]:
            out[policy]["mean_seconds"] = into["seconds"] / into["timed"]
    return {"policies": out}


def cell(stats: dict | None) -> str:
    if stats is None:
        return ""
    lo, hi = stats["ci95"]
    return f"{stats['success_rate']:.1%} [{lo:.1%}-{hi:.1%}]"


def table(evaluations: list[tuple[str, dict]], policies: list[str]) -> list[str]:
    """The Markdown lines of the success table and of the seconds table."""
    head = "| evaluation | trials | " + " | ".join(f"`{p}`" for p in policies) + " | best - oracle |"
    rule = "|" + "---|" * (len(policies) + 3)
    lines = [head, rule]
    for label, result in evaluations:
        stats = result["policies"]
        trials = max((s["trials"] for s in stats.values()), default=0)
        gap = ""
        if "oracle" in stats:
            others = [s["success_rate"] for p, s in stats.items() if p not in ("oracle", "random")]
            if others:
                gap = f"{100 * (max(others) - stats['oracle']['success_rate']):+.1f} pts"
        lines.append(f"| {label} | {trials} | "
                     + " | ".join(cell(stats.get(p)) for p in policies) + f" | {gap} |")
    lines += ["", "| evaluation (seconds per plan) | " + " | ".join(f"`{p}`" for p in policies) + " |",
              "|" + "---|" * (len(policies) + 1)]
    for label, result in evaluations:
        seconds = {p: s["mean_seconds"] for p, s in result["policies"].items() if "mean_seconds" in s}
        lines.append(f"| {label} | " + " | ".join(
            f"{seconds[p]:.2f}" if p in seconds else "" for p in policies) + " |")
    return lines


def chosen(result: dict, policies: list[str] | None = None) -> str:
    """The policy of `result` (an eval.json) with the most successes among `policies` (default:
    those it evaluated but random and oracle), a tie to the one named first."""
    stats = result["policies"]
    if policies:
        candidates = [p for p in policies if p in stats]
    else:
        candidates = [p for p in stats if p not in ("random", "oracle")]
    if not candidates:
        named = ", ".join(policies) if policies else "a policy but random and oracle"
        raise SystemExit(f"--choose: the evaluation holds none of {named}; give --policies it "
                         "evaluated.")
    return max(candidates, key=lambda p: (stats[p]["successes"], -candidates.index(p)))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", metavar="[LABEL=]EVAL_FOLDER")
    parser.add_argument("--policies", nargs="*", help="columns, in order (default: every policy)")
    parser.add_argument("--choose", action="store_true",
                        help="print each folder's policy with the most successes among --policies")
    args = parser.parse_args(argv)
    evaluations = [load(spec) for spec in args.folders]
    if args.choose:
        print("\n".join(chosen(result, args.policies) for _, result in evaluations))
        return
    policies = args.policies or list(dict.fromkeys(
        p for _, result in evaluations for p in result["policies"]))
    print("\n".join(table(evaluations, policies)))


if __name__ == "__main__":
    main()
