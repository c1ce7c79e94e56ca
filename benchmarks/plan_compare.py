"""Two `plan eval` folders compared trial by trial: each policy's success in both (at one label
threshold, whatever the models were trained with), Wilson intervals, and the paired difference.

`plan eval` draws a trial's scene from the seed and the trial number alone, so two evaluations
with the same seed, meshes and render settings plan on the same scenes; the script checks that
(object and stable pose of every trial) before pairing. Success is recomputed from each trial's
record in trials.jsonl: collision-free and robust quality above `--threshold` (default 0.002,
Dex-Net's), so a model trained on labels at another threshold is judged by the same rule.

    python benchmarks/plan_compare.py BASELINE_EVAL OTHER_EVAL [--threshold 0.002]
        [--policies cem rank50 ...] [--pair rank50:rank100 ...]

Either side may be a comma list of folders, evaluations of the same meshes with other seeds
(`plan eval --seed`): their trials are pooled, the i-th folder of BASELINE paired with the i-th of
OTHER, so 240 trials at seed 0 and 240 at seed 1 compare as 480 paired trials. A list whose two
folders were evaluated with the same seed (by their settings.json) is refused: its trials would
count the same scenes twice.

`--pair A:B` pairs BASELINE's policy A with OTHER's policy B instead of same-named policies, so
two policies of one evaluation compare trial by trial too (give the folder twice). A trial's
scene does not depend on the policy, only its plan does.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plan.evaluate import wilson_interval  # noqa: E402


def trials(spec: Path | str) -> dict[tuple[tuple[int, int], str], dict]:
    """The records of one evaluation folder, or of a comma list of them, by ((the folder's place
    in the list, trial), policy)."""
    folders = [Path(part) for part in str(spec).split(",") if part]
    refuse_repeated_seeds(folders)
    out = {}
    for index, folder in enumerate(folders):
        path = folder / "trials.jsonl"
        if not path.is_file():
            raise SystemExit(f"{path}: no such file; give a folder `plan eval --out` wrote.")
        records = (json.loads(line) for line in path.read_text().splitlines() if line.strip())
        out.update({((index, r["trial"]), r["policy"]): r for r in records})
    return out


def refuse_repeated_seeds(folders: list[Path]) -> None:
    """Refuse to pool two evaluation folders whose settings.json name the same seed: they planned
    on the same scenes, so pooling would count each scene twice."""
    seeds: dict[int, Path] = {}
    for folder in folders if len(folders) > 1 else []:
        settings = folder / "settings.json"
        if not settings.is_file():
            continue
        seed = json.loads(settings.read_text()).get("config", {}).get("seed")
        if seed in seeds:
            raise SystemExit(f"{folder} and {seeds[seed]} were both evaluated with seed {seed}, "
                             "so they planned on the same scenes; pool evaluations of other "
                             "`plan eval --seed`.")
        seeds[seed] = folder


def _trial_name(key: tuple[int, int]) -> str:
    index, trial = key
    return f"trial {trial}" if index == 0 else f"trial {trial} of folder {index + 1}"


def compare(base: dict, other: dict, policy: str, threshold: float,
            other_policy: str | None = None) -> dict:
    """Success of `policy` in both evaluations (of `other_policy` in `other`, when given) on their
    common trials, and the paired difference (other - base) with its 95% normal interval."""
    mate = other_policy or policy
    common = sorted(t for (t, p) in base if p == policy and (t, mate) in other)
    if not common:
        raise SystemExit(f"policy {policy}" + (f" against {mate}" if mate != policy else "")
                         + ": no trial evaluated in both folders.")
    for t in common:
        a, b = base[(t, policy)], other[(t, mate)]
        if (a["object"], a["pose_index"]) != (b["object"], b["pose_index"]):
            raise SystemExit(f"{_trial_name(t)}: the two evaluations planned on other scenes; give "
                             "two evaluations with the same seed, meshes and render settings.")

    def ok(r: dict) -> int:
        return int(bool(r["collision_free"]) and r["robust_quality"] > threshold)

    a = [ok(base[(t, policy)]) for t in common]
    b = [ok(other[(t, mate)]) for t in common]
    n = len(common)
    diff = [y - x for x, y in zip(a, b)]
    mean = sum(diff) / n
    sd = math.sqrt(sum((d - mean) ** 2 for d in diff) / max(n - 1, 1))
    return {"policy": policy if mate == policy else f"{policy}:{mate}", "trials": n, "base": sum(a) / n, "other": sum(b) / n,
            "base_interval": wilson_interval(sum(a), n), "other_interval": wilson_interval(sum(b), n),
            "difference": mean, "interval": (mean - 1.96 * sd / math.sqrt(n),
                                             mean + 1.96 * sd / math.sqrt(n)),
            "gained": sum(d > 0 for d in diff), "lost": sum(d < 0 for d in diff)}


def pair_of(text: str) -> tuple[str, str]:
    a, sep, b = text.partition(":")
    if not (sep and a and b):
        raise SystemExit(f"--pair {text}: give two policy names joined by a colon, as rank50:rank100.")
    return a, b


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", help="a plan eval folder, or a comma list of them (other seeds)")
    parser.add_argument("other", help="the same, paired folder by folder with BASE")
    parser.add_argument("--threshold", type=float, default=0.002)
    parser.add_argument("--policies", nargs="*", help="default: those both folders evaluated")
    parser.add_argument("--pair", nargs="*", default=[], metavar="A:B",
                        help="BASE's policy A against OTHER's policy B (instead of --policies)")
    args = parser.parse_args(argv)
    if args.base.count(",") != args.other.count(","):
        raise SystemExit(f"BASE {args.base} and OTHER {args.other} list other numbers of folders; "
                         "give one folder per seed on each side, in the same order.")
    base, other = trials(args.base), trials(args.other)
    pairs = [pair_of(text) for text in args.pair]
    policies = args.policies or sorted({p for _, p in base} & {p for _, p in other})
    pairs = pairs or [(p, p) for p in policies]
    print(f"success = collision-free and robust quality > {args.threshold:g}; "
          f"{args.base} against {args.other}")
    width = max(8, *(len(a if a == b else f"{a}:{b}") for a, b in pairs))
    print(f"{'policy':<{width}} {'trials':>6} {'base':>22} {'other':>22} {'paired difference':>28}")
    for policy, mate in pairs:
        r = compare(base, other, policy, args.threshold, mate)
        lo, hi = r["interval"]
        print(f"{r['policy']:<{width}} {r['trials']:>6} {r['base']:6.1%} [{r['base_interval'][0]:5.1%}-"
              f"{r['base_interval'][1]:5.1%}] {r['other']:6.1%} [{r['other_interval'][0]:5.1%}-"
              f"{r['other_interval'][1]:5.1%}] {100 * r['difference']:+5.1f} pts "
              f"[{100 * lo:+.1f}, {100 * hi:+.1f}] +{r['gained']}/-{r['lost']}")


if __name__ == "__main__":
    main()
