"""One grammar for a refused config value in datagen, train and plan (datagen/config.py):
"<key> (<flag>) is <value>: give <a valid value>.", the flag named where one sets the key.
datagen's table of bad values is in tests/test_config.py; train's and plan's are here."""

from __future__ import annotations

import dataclasses
import re

import pytest

from datagen.config import ConfigError, refused
from plan.config import (EVAL_FLAGS, EVAL_RULES, GRASP_FLAGS, PLAN_RULES, EvalConfig, PlanConfig,
                         load_eval_config, load_plan_config)
from train.config import FLAGS as TRAIN_FLAGS
from train.config import RULES as TRAIN_RULES
from train.config import TrainConfig, load_config, validate


def refusal(key: str, value, flags: dict) -> str:
    """The pattern of the one sentence refusing `value` for `key`."""
    named = f"{key} ({flags[key]})" if key in flags else key
    return rf"^{re.escape(named)} is {re.escape(repr(value))}: give [^\n]+\.$"


def _with(config, key: str, value):
    """`config` with the dotted `key` replaced (bypassing the YAML type checks)."""
    head, _, rest = key.partition(".")
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: _with(getattr(config, head), rest, value)})


# One out-of-range or unknown value per checked key of a train config.
TRAIN_BAD = {
    "split": "random", "arch": "resnet", "optimizer": "rmsprop", "device": "tpu",
    "class_weight": "inverse", "precision": "fp16", "aug": "sym,blur", "recipe": "fast",
    "target": "quality", "init": "xavier", "train_fraction": 1.0, "seed": -1, "lr_decay_epochs": -0.5,
    "batch_size": 0, "lr_decay_steps": 0, "block_rows": 0, "window_batches": 0,
    "checkpoint_every": 0, "log_every": 0, "gp_grid": 0,
    "epochs": -1, "steps": -1, "workers": -1, "eval_every": -1, "max_train_ids": -1,
    "lr": -0.001, "lr_decay": 0.0, "weight_decay": -1e-5, "momentum": 1.0, "gamma_shape": 0.0,
    "gp_prob": 1.5, "gp_sigma": -0.001, "rank_weight": -0.5, "group_rows": 0,
}
# One per checked key of a plan config (`plan grasp`), and of the keys `plan eval` adds.
PLAN_BAD = {
    "seed": -1, "policy": "greedy", "rank_samples": 0, "batch_size": 0, "inpaint_rescale": 1.5,
    "sampler.friction_coef": 0.0, "sampler.depth_grad_thresh": -0.001,
    "sampler.downsample_rate": 0, "sampler.max_rejection_samples": 0,
    "sampler.min_depth_offset": -0.005, "sampler.depth_window": -1,
    "sampler.max_edge_pixels": 1, "sampler.depth_grad_gaussian_sigma": -1.0,
    "sampler.max_dist_from_center": 0.0, "sampler.min_dist_from_boundary": -1.0,
    "sampler.min_grasp_dist": -1.0, "sampler.angle_dist_weight": -1.0, "cem.gmm_em_iters": 0,
    "cem.num_seed_samples": 1, "cem.num_iters": -1,
    "cem.num_gmm_samples": 0, "cem.elite_frac": 0.0, "cem.gmm_component_frac": 1.5,
    "cem.gmm_reg_covar": 0.0, "cem.segmask_tries": -1, "cem.final_choice": "first",
    "sampler.width_depth": "table", "inference": "tensorrt", "fast_inference": "gpu",
    "views": 3,
}
PLAN_BAD.update({key.replace("cem.", "fast.", 1): value for key, value in list(PLAN_BAD.items())
                 if key.startswith("cem.")})  # the fast policy's section takes cem's rules
EVAL_BAD = {"seed": -2, "quality_samples": 0, "oracle_samples": 0, "oracle_candidates": 0,
            "grid_trials": -1}


def test_every_rule_has_a_bad_value_here():
    assert set(TRAIN_BAD) == set(TRAIN_RULES)
    assert set(PLAN_BAD) == set(PLAN_RULES)
    assert set(EVAL_BAD) | {f"plan.{key}" for key in PLAN_BAD} == set(EVAL_RULES)


@pytest.mark.parametrize("key", sorted(TRAIN_BAD))
def test_each_bad_train_value_is_refused_in_the_grammar(key):
    config = _with(TrainConfig(data="data", out="run"), key, TRAIN_BAD[key])
    with pytest.raises(ConfigError, match=refusal(key, TRAIN_BAD[key], TRAIN_FLAGS)):
        validate(config)


@pytest.mark.parametrize("key", sorted(PLAN_BAD))
def test_each_bad_plan_value_is_refused_in_the_grammar(key):
    nested = {}
    level = nested
    *parents, leaf = key.split(".")
    for part in parents:
        level = level.setdefault(part, {})
    level[leaf] = PLAN_BAD[key]
    with pytest.raises(ConfigError, match=refusal(key, PLAN_BAD[key], GRASP_FLAGS)):
        load_plan_config(None, nested)
    # under `plan eval` the same key sits under plan:
    with pytest.raises(ConfigError, match=refusal(f"plan.{key}", PLAN_BAD[key], EVAL_FLAGS)):
        load_eval_config(None, {"plan": nested})


@pytest.mark.parametrize("key", sorted(EVAL_BAD))
def test_each_bad_eval_value_is_refused_in_the_grammar(key):
    with pytest.raises(ConfigError, match=refusal(key, EVAL_BAD[key], EVAL_FLAGS)):
        load_eval_config(None, {key: EVAL_BAD[key]})


def test_defaults_are_valid():
    validate(TrainConfig(data="data", out="run"))
    load_plan_config(None)
    assert load_eval_config(None) == EvalConfig() and load_plan_config(None) == PlanConfig()


def test_a_config_file_key_without_a_flag_is_named_by_its_key(tmp_path):
    """block_rows has no flag: the key alone, never a flag that does not exist."""
    path = tmp_path / "train.yaml"
    path.write_text("block_rows: 0\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, {"data": "data", "out": "run"})
    assert str(info.value) == "block_rows is 0: give an integer of at least 1."
    with pytest.raises(ConfigError) as info:
        load_config(None, {"data": "data", "out": "run", "batch_size": 0})
    assert str(info.value) == "batch_size (--batch-size) is 0: give an integer of at least 1."


@pytest.mark.parametrize("values,message", [
    ({"val_fraction": 0.6, "test_fraction": 0.5},
     "val_fraction (--val-fraction) is 0.6 and test_fraction (--test-fraction) is 0.5: give "
     "shares with val_fraction above 0, test_fraction at least 0 and their sum below 1."),
    ({"train_fraction": 0.95, "test_fraction": 0.1},
     "train_fraction is 0.95 and test_fraction (--test-fraction) is 0.1: they leave no "
     "validation side; drop train_fraction and give --val-fraction and --test-fraction."),
    ({"epochs": 0, "steps": 0},
     "epochs (--epochs) is 0 and steps (--steps) is 0: that trains nothing; give one of them "
     "above 0."),
])
def test_keys_checked_together_are_named_together(values, message):
    with pytest.raises(ConfigError) as info:
        validate(dataclasses.replace(TrainConfig(data="data", out="run"), **values))
    assert str(info.value) == message


def test_ordered_plan_keys_are_named_together():
    with pytest.raises(ConfigError) as info:
        load_plan_config(None, {"sampler": {"min_depth_offset": 0.05, "max_depth_offset": 0.04}})
    assert str(info.value) == ("sampler.min_depth_offset is 0.05 and sampler.max_depth_offset is "
                               "0.04: give sampler.min_depth_offset at most "
                               "sampler.max_depth_offset.")


@pytest.mark.parametrize("load,yaml_text,message", [
    (load_config, "block_rows: many\n", "block_rows is 'many': give an integer."),
    (load_config, "batch_size: 1.5\n", "batch_size (--batch-size) is 1.5: give an integer."),
    (load_config, "compile: 1\n", "compile (--compile) is 1: give true or false."),
    (load_plan_config, "cem: {elite_frac: high}\n", "cem.elite_frac is 'high': give a number."),
    (load_plan_config, "cem: 3\n", "cem is 3: give a mapping of cem keys to values."),
    (load_plan_config, "sampler: {radius: 3}\n", "sampler.radius is 3: no such key; use one of "),
])
def test_a_value_of_the_wrong_type_is_refused_in_the_grammar(tmp_path, load, yaml_text, message):
    path = tmp_path / "config.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ConfigError) as info:
        load(path, {"data": "data", "out": "run"} if load is load_config else None)
    assert str(info.value).startswith(f"--config {path}: {message}")


def test_train_flags_are_the_flags_of_train_fit():
    """FLAGS names exactly the `train fit` flags that set a TrainConfig key."""
    from train.cli import _parser

    fit = next(a for a in _parser()._actions if a.dest == "command").choices["fit"]
    keys = {f.name for f in dataclasses.fields(TrainConfig)}
    flags = {a.dest: a.option_strings[0] for a in fit._actions
             if a.dest in keys and a.option_strings}
    assert flags == TRAIN_FLAGS


def test_refused_names_every_key_given():
    error = refused([("a.b", 1), ("c", "x")], "give a.b below c", {"c": "--c"})
    assert str(error) == "a.b is 1 and c (--c) is 'x': give a.b below c."


@pytest.mark.parametrize("prog", ["datagen", "train", "plan"])
def test_the_three_clis_print_a_refused_value_with_one_prefix(prog, tmp_path, capsys):
    """`<prog> <command>: <sentence>`, one line, exit status 2, nothing written."""
    from datagen.cli import main as datagen_main
    from plan.cli import main as plan_main
    from train.cli import main as train_main

    config = tmp_path / "bad.yaml"
    out = tmp_path / "out"
    cases = {
        "datagen": (datagen_main, "quality: {max_samples: 0}\n",
                    ["build", "--meshes", str(tmp_path), "--out", str(out)],
                    "datagen build: quality.max_samples is 0: give an integer of at least 1."),
        "train": (train_main, "block_rows: 0\n",
                  ["fit", "--data", str(tmp_path / "data"), "--out", str(out)],
                  "train fit: block_rows is 0: give an integer of at least 1."),
        "plan": (plan_main, "sampler: {downsample_rate: 0}\n",
                 ["grasp", "--model", str(tmp_path / "run"), "--depth", str(tmp_path / "d.npy"),
                  "--intr", str(tmp_path / "camera.intr")],
                 "plan grasp: sampler.downsample_rate is 0: give an integer of at least 1."),
    }
    main, text, argv, expected = cases[prog]
    config.write_text(text)
    capsys.readouterr()
    assert main([*argv, "--config", str(config)]) == 2
    assert capsys.readouterr().err.strip() == expected
    assert not out.exists()


def test_a_flag_that_sets_no_key_is_refused_in_the_grammar(tmp_path, capsys):
    from datagen.cli import main as datagen_main
    from plan.cli import main as plan_main

    capsys.readouterr()
    assert datagen_main(["build", "--meshes", str(tmp_path), "--out", str(tmp_path / "out"),
                         "--workers", "0"]) == 2
    assert capsys.readouterr().err.strip() == \
        "datagen build: --workers is 0: give an integer of at least 1."
    assert plan_main(["eval", "--model", str(tmp_path), "--meshes", str(tmp_path), "--trials", "0",
                      "--out", str(tmp_path / "eval")]) == 2
    assert capsys.readouterr().err.strip() == \
        "plan eval: --trials is 0: give an integer of at least 1."
