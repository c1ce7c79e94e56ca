"""Every configurable value of `plan grasp` and `plan eval`, with its Dex-Net 2.0 reference default.

The sampler and cross-entropy values are gqcnn's published Dex-Net 2.0 policy config
(docs/references.md); the sampler's section (`SamplerConfig`) and its rules are datagen's, shared
with an on-policy build. Crop sizes, gripper width, label threshold, camera ranges and physics are
not here: they come from the dataset the model was trained on (its manifest), so planning and
evaluation see what training saw. A YAML file given with `--config` overrides any subset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen.config import (SAMPLER_ORDERED, SAMPLER_RULES, Rule, SamplerConfig, above,
                            check_rules, integer_at_least, load_yaml_config, one_of)
from plan.inference import INFERENCE_CHOICES
from plan.model import VIEWS
from plan.policy import FINAL_CHOICES, POLICIES


@dataclass
class CEMConfig:
    num_seed_samples: int = 250  # antipodal candidates scored first
    num_iters: int = 3  # refits of the mixture
    num_gmm_samples: int = 50  # grasps drawn from the mixture per iteration
    elite_frac: float = 0.25  # top share of scored grasps the mixture is fitted on
    gmm_component_frac: float = 0.4  # mixture components per elite grasp
    gmm_reg_covar: float = 0.01  # added to each covariance diagonal (normalised features)
    gmm_em_iters: int = 50  # EM iterations per fit (it stops earlier once converged)
    # with a segmask, a mixture draw whose centre is off it is drawn again, up to this many times
    # a round (gqcnn: 100); 0 keeps every draw
    segmask_tries: int = 0
    # the grasp returned: "last" the best of the last draw (Dex-Net 2.0); "elite" the best of
    # every grasp scored, seeds and draws of all rounds
    final_choice: str = "last"


def _fast_cem() -> CEMConfig:
    # the `fast` policy: 100 seeds and two refits (200 evaluations, half of cem's), draws kept on
    # the segmask, the best grasp of all scored returned (docs/planning.md has the measurements)
    return CEMConfig(num_seed_samples=100, num_iters=2, segmask_tries=100, final_choice="elite")


@dataclass
class PlanConfig:
    seed: int = 0  # planning draws (sampler, mixture); Dex-Net's policy is deterministic too
    policy: str = "cem"  # a name in plan/policy.py POLICIES: cem | rank | random
    rank_samples: int = 250  # candidates scored by `rank`
    batch_size: int = 256  # crops per network forward pass
    inpaint_rescale: float = 0.5  # holes are inpainted on the image shrunk by this factor
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    cem: CEMConfig = field(default_factory=CEMConfig)
    # the network's inference path for every policy but `fast` (plan/inference.py): eager (the
    # network as loaded) | channels_last | bf16 | compile | onnxruntime | openvino |
    # openvino_bf16 | auto
    inference: str = "eager"
    fast: CEMConfig = field(default_factory=_fast_cem)  # the `fast` policy's cross-entropy method
    fast_inference: str = "auto"  # the `fast` policy's inference path (auto: the fastest here)
    # score 0, without the network, every grasp whose open gripper (the model's dataset's, boxes)
    # would meet a surface the depth image shows on its way down the optical axis
    # (datagen/image_grasps.py clear_of_surface); false (--no-free-space): Dex-Net 2.0's policy,
    # the network alone. On by default since 2026-12-21: it raised success on the held-out
    # objects with every network measured and halves a plan's network time (docs/planning.md)
    free_space: bool = True
    # 1: score each grasp's crop; 2: the mean over it and its 180-degree turn (the same grasp,
    # jaws swapped); 4: also its two mirror images (plan/model.py symmetric_views)
    views: int = 1
    # a rerank file (benchmarks/plan_candidates.py --fit-rerank): the policy's score becomes a
    # logistic regression of success on the network's logit and the grasp's place on the object
    # (plan/rerank.py), fitted for one network on training objects' judged candidates
    rerank: str = ""  # "" : none

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class EvalConfig:
    seed: int = 0  # trial draws: object, stable pose, camera, and each policy's planning seed
    quality_samples: int = 100  # perturbations for the robust quality of a planned grasp
    oracle_samples: int = 25  # perturbations per candidate when the oracle ranks them
    oracle_candidates: int = 250  # antipodal candidates the oracle chooses from
    grid_trials: int = 8  # trials (rows) drawn in grid.png
    segmask: bool = False  # pass each policy (and the oracle) the object's rendered mask
    plan: PlanConfig = field(default_factory=PlanConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# The flags of `plan grasp` and of `plan eval` that set each key, named beside it in errors.
GRASP_FLAGS = {"policy": "--policy", "seed": "--seed", "free_space": "--free-space",
               "rerank": "--rerank"}
EVAL_FLAGS = {"seed": "--seed", "quality_samples": "--quality-samples",
              "plan.free_space": "--free-space", "plan.rerank": "--rerank"}

_SHARE: Rule = (lambda v: 0 < v <= 1, "a number in (0, 1]")
# Every range and enum of a plan config, by key (datagen.config's grammar and rule makers).
PLAN_RULES: dict[str, Rule] = {
    "seed": integer_at_least(0),
    "policy": one_of(POLICIES),  # plan/policy.py: a policy added there is valid here
    "rank_samples": integer_at_least(1),
    "batch_size": integer_at_least(1),
    "inpaint_rescale": _SHARE,
    **{f"sampler.{key}": rule for key, rule in SAMPLER_RULES.items()},  # datagen's, shared
    "cem.num_seed_samples": integer_at_least(2),
    "cem.num_iters": integer_at_least(0),
    "cem.num_gmm_samples": integer_at_least(1),
    "cem.elite_frac": _SHARE,
    "cem.gmm_component_frac": _SHARE,
    "cem.gmm_reg_covar": above(0),
    "cem.gmm_em_iters": integer_at_least(1),
    "cem.segmask_tries": integer_at_least(0),
    "cem.final_choice": one_of(FINAL_CHOICES),
    "inference": one_of(INFERENCE_CHOICES),
    "fast_inference": one_of(INFERENCE_CHOICES),
    "views": (lambda v: v in VIEWS, "1, 2 or 4"),
}
# the `fast` policy's section takes cem's rules
PLAN_RULES.update({key.replace("cem.", "fast.", 1): rule for key, rule in list(PLAN_RULES.items())
                   if key.startswith("cem.")})
PLAN_ORDERED = tuple((f"sampler.{low}", f"sampler.{high}", strict)
                     for low, high, strict in SAMPLER_ORDERED)
# `plan eval` reads the planning keys under `plan:`
EVAL_RULES: dict[str, Rule] = {
    "seed": integer_at_least(0),
    "quality_samples": integer_at_least(1),
    "oracle_samples": integer_at_least(1),
    "oracle_candidates": integer_at_least(1),
    "grid_trials": integer_at_least(0),
    **{f"plan.{key}": rule for key, rule in PLAN_RULES.items()},
}
EVAL_ORDERED = tuple((f"plan.{low}", f"plan.{high}", strict) for low, high, strict in PLAN_ORDERED)


def check_plan_config(config: PlanConfig) -> PlanConfig:
    """Raise ConfigError naming the key, its flag, its value and what to give if a value cannot
    work; return config."""
    check_rules(config, PLAN_RULES, GRASP_FLAGS, PLAN_ORDERED)
    return config


def load_plan_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> PlanConfig:
    """Defaults, then the YAML file at `path` (if any), then `overrides` (nested dict)."""
    return check_plan_config(load_yaml_config(PlanConfig(), path, overrides, GRASP_FLAGS))


def load_eval_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> EvalConfig:
    """Defaults, then the YAML file (keys of EvalConfig, planning keys under `plan:`), then flags."""
    config = load_yaml_config(EvalConfig(), path, overrides, EVAL_FLAGS)
    check_rules(config, EVAL_RULES, EVAL_FLAGS, EVAL_ORDERED)
    return config
