"""Every error that ``torchrl_adventurer.config`` raises for a bad command line.

One case per error site: each ``errs.append`` of ``PPOConfig.validate`` and each
``raise`` of ``_convert`` / ``parse_overrides``. Each case gives the overrides
that trigger the error and a regex of the message that names the key (and, where
the message has one, the bad value). ``test_every_config_error_has_a_case`` fails
when an error is added to config.py without a case here.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import sys
import textwrap
import typing

import pytest
import torch

from torchrl_adventurer import config
from torchrl_adventurer.config import PPOConfig, parse_cli, parse_overrides

#: (id, overrides, message regex); grouped by the function whose error site they hit
VALIDATE_CASES = [
    ("env", ["env=tetris"], r"env='tetris' is not one of montezuma, "),
    ("novelty", ["novelty=bogus"], r"novelty='bogus' is not one of none, .*bigan"),
    ("positive", ["total_frames=0"], r"total_frames must be positive, got 0"),
    ("unit_interval", ["gamma_ext=1.5"], r"gamma_ext must lie in \[0, 1\], got 1\.5"),
    ("novelty_fraction", ["novelty_fraction=0"], r"novelty_fraction must lie in \(0, 1\], got 0\.0"),
    ("novelty_lr", ["novelty_lr=0"], r"novelty_lr must be positive, or none .*, got 0\.0"),
    # names both keys and neither value (see the report)
    ("beta", ["beta=-1"], r"beta must be >= 0, got -1.0"),
    ("lr", ["lr=nan"], r"lr must be positive, got nan"),
    ("max_episode_steps", ["max_episode_steps=0"], r"max_episode_steps must be positive or none .*, got 0"),
    ("layout_seed", ["layout_seed=-1"], r"layout_seed must be >= 0, or none .*, got -1"),
    (
        "intrinsic_norm_decay",
        ["intrinsic_norm_decay=1"],
        r"intrinsic_norm_decay must lie in \(0, 1\), or be none .*, got 1\.0",
    ),
    ("obs_norm_warmup", ["obs_norm_warmup=-1"], r"obs_norm_warmup must be >= 0, got -1"),
    ("random_policy", ["policy=random"], r"policy=random trains nothing, .* set novelty=none, or resettable=true"),
    (
        "random_policy_premise_collector",
        ["policy=random", "resettable=true", "collector=multi"],
        r"policy=random with the premise .* collector=multi .*: set collector=single",
    ),
    (
        "memory_ranking_alone",
        ["memory_ranking=uniform"],
        r"memory_ranking is a resettable=true key: set resettable=true",
    ),
    (
        "memory_ranking_weighting",
        ["resettable=true", "memory_ranking=uniform", "memory_weighting=novelty"],
        r"memory_ranking=uniform keeps random draws there: set memory_weighting=uniform",
    ),
    (
        "memory_ranking_new_states",
        ["resettable=true", "memory_ranking=uniform", "memory_probability=auto", "memory_share_rule=new_states"],
        r"memory_share_rule=new_states compares novelty .*: set another memory_share_rule",
    ),
    (
        "random_policy_episodic",
        ["policy=random", "resettable=true", "episodic=product"],
        r"episodic=product shapes the policy's reward, and policy=random learns none: set episodic=none",
    ),
    (
        "resettable_without_novelty",
        ["novelty=none", "resettable=true"],
        r"resettable=true needs a novelty estimator \(novelty=none",
    ),
    (
        "concurrent_without_novelty",
        ["novelty=none", "novelty_concurrent=true"],
        r"novelty_concurrent=true runs the estimator's update beside PPO's: set novelty=",
    ),
    (
        "memory_probability",
        ["memory_probability=0.5"],
        r"memory_probability is a resettable=true key: set resettable=true",
    ),
    (
        "memory_share_rule",
        ["resettable=true", "memory_share_rule=success_gap"],
        r"memory_share_rule=success_gap sets an adaptive share: set memory_probability=auto",
    ),
    (
        "memory_admission_alone",
        ["memory_admission=memory"],
        r"memory_admission is a resettable=true key: set resettable=true",
    ),
    (
        "memory_policy_alone",
        ["memory_policy=random"],
        r"memory_policy is a resettable=true key: set resettable=true",
    ),
    (
        "memory_policy_random_policy",
        ["policy=random", "resettable=true", "memory_policy=random"],
        r"policy=random plays every episode at random already: leave memory_policy=policy",
    ),
    (
        "memory_policy_all_from_memory",
        ["resettable=true", "memory_policy=random"],
        r"memory_policy=random trains PPO on .* memory_probability=1.0 .*: set memory_probability below 1",
    ),
    (
        "memory_policy_goal_learned",
        ["resettable=true", "memory_policy=random", "memory_probability=auto"],
        r"memory_share_rule=goal_learned starts every one from the memory .*: set a fixed memory_probability",
    ),
    (
        "memory_policy_collector",
        ["resettable=true", "memory_policy=random", "memory_probability=0.5", "collector=multi"],
        r"memory_policy=random switches the actions .* collector=multi .*: set collector=single",
    ),
    # names both keys and neither value (see the report)
    ("eval_every", ["eval_every=-1"], r"eval_every must be >= 0 \(0: no evaluation\), got -1"),
    ("eval_max_steps", ["eval_max_steps=0"], r"eval_max_steps must be positive, got 0"),
    (
        "ray_num_envs",
        ["collector=ray", "num_envs=3"],
        r"num_envs=3 must be a multiple of num_collectors \* num_workers_per_collector = 2",
    ),
    (
        "ray_resettable",
        ["collector=ray", "resettable=true", "num_workers_per_collector=2", "num_envs=8"],
        r"resettable=true with collector=ray .*: set num_workers_per_collector=1",
    ),
    (
        "ray_keys",
        ["ray_address=auto"],
        r"ray_address and num_workers_per_collector are collector=ray keys: set collector=ray",
    ),
    ("multi_keys", ["mp_start_method=spawn"], r"mp_start_method is a collector=multi \(or async\) key: set collector"),
    (
        "multi_num_envs",
        ["collector=multi", "num_envs=3", "num_workers=2"],
        r"num_envs=3 must be a multiple of num_workers=2",
    ),
    (
        "minibatches",
        ["num_minibatches=3"],
        r"the batch \(num_envs \* rollout_steps = 1024\) must split into num_minibatches=3",
    ),
    ("device", ["device=tpu"], r"device='tpu' must be cpu or cuda"),
    ("cuda_with_workers", ["device=cuda", "collector=multi"], r"device=cuda runs with collector=single and resettable"),
    ("cuda_missing", ["device=cuda:0"], r"device=cuda:0 but torch sees no CUDA GPU .*or device=cpu"),
    ("episodic_without_novelty", ["novelty=none", "episodic=product"], r"episodic=product combines an episodic bonus"),
    ("episodic_product_ensemble", ["novelty=bigan+rnd", "episodic=product"], r"needs non-negative.*set episodic=sum"),
    ("episodic_ridge", ["episodic_ridge=0"], r"episodic_ridge must be positive, got 0"),
    (
        "policy_obs_norm_on_images",
        ["env=multiroom", "policy_obs_norm=true"],
        r"policy_obs_norm normalises vector observations, and multiroom gives images",
    ),
    (
        "symbolic_off_minigrid",
        ["env=montezuma", "minigrid_obs=symbolic"],
        r"minigrid_obs=symbolic is a MiniGrid key, and montezuma is not a MiniGrid task",
    ),
    (
        "embedding_without_episodic",
        ["novelty=rnd", "episodic_embedding=inverse_dynamics"],
        r"episodic_embedding=inverse_dynamics is the episodic bonus's embedding.*set episodic=product",
    ),
]
CONVERT_CASES = [
    (
        "literal",
        ["collector=threads"],
        r"bad value for collector: collector='threads': choose one of single, multi, ray",
    ),
    ("bool", ["progress=maybe"], r"bad value for progress: progress='maybe': expected true or false"),
    ("int", ["seed=1.5"], r"bad value for seed: seed='1\.5': expected an integer"),
    ("dict", ["novelty_kwargs=[1]"], r"bad value for novelty_kwargs: novelty_kwargs='\[1\]': expected a JSON object"),
    ("float_or_auto", ["resettable=true", "memory_probability=often"], r"'often': expected float or auto"),
]
PARSE_OVERRIDES_CASES = [
    ("not_key_value", ["total_frames"], r"argument 'total_frames' is not key=value"),
    ("renamed", ['extra={"latent_dim": 8}'], r"config key 'extra' is now 'novelty_kwargs'"),
    ("unknown_key", ["evn=montezuma"], r"unknown config key 'evn'; known keys: env, "),
]
CASES = {"validate": VALIDATE_CASES, "_convert": CONVERT_CASES, "parse_overrides": PARSE_OVERRIDES_CASES}
ALL_CASES = [case for cases in CASES.values() for case in cases]


@pytest.fixture(autouse=True)
def _no_gpu(monkeypatch):
    """The config's errors as on a machine without a GPU, wherever the suite runs."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.mark.parametrize(("overrides", "message"), [pytest.param(o, m, id=i) for i, o, m in ALL_CASES])
def test_a_bad_config_raises_an_error_naming_the_problem(overrides, message):
    with pytest.raises(ValueError, match=message) as info:
        parse_overrides(overrides)
    if str(info.value).startswith("bad config: "):  # validate joins its errors with "; "
        assert "; " not in str(info.value), f"{overrides} triggers more than one error: make the case specific"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        pytest.param(["lr=abc"], r"bad value for lr: could not convert string to float: 'abc'", id="float"),
        pytest.param(
            ["seed=abc"], r"bad value for seed: could not convert string to float: 'abc'", id="int_not_a_number"
        ),
        pytest.param(["seed="], r"bad value for seed: could not convert string to float: ''", id="int_empty"),
        # json's message names the position, not the value (see the report)
        pytest.param(["novelty_kwargs={bad"], r"bad value for novelty_kwargs: Expecting property name", id="json"),
    ],
)
def test_errors_python_raises_while_parsing_a_value_name_the_key(overrides, message):
    """float() and json.loads() errors inside _convert, re-raised by parse_overrides' except clause."""
    with pytest.raises(ValueError, match=message):
        parse_overrides(overrides)


@pytest.mark.parametrize(
    "overrides",
    [
        pytest.param(["num_minibatches=0"], id="num_minibatches"),
        pytest.param(["collector=multi", "num_workers=0"], id="num_workers"),
        pytest.param(["collector=ray", "num_collectors=0"], id="num_collectors"),
    ],
)
def test_a_zero_divisor_is_reported_as_not_positive(overrides):
    key = overrides[-1].split("=")[0]
    with pytest.raises(ValueError, match=f"{key} must be positive, got 0"):
        parse_overrides(overrides)


# ---- every error site of config.py has a case


def _error_sites(func) -> list[int]:
    """Line numbers (in config.py) of the errors a function raises: every
    ``errs.append(...)`` and every ``raise`` but those that only relay others
    (validate's ``raise ValueError("bad config: " + "; ".join(errs))`` and
    parse_overrides' re-raise in its ``except`` clause)."""
    lines, start = inspect.getsourcelines(func)
    tree = ast.parse(textwrap.dedent("".join(lines)))
    relays = {id(n) for handler in ast.walk(tree) if isinstance(handler, ast.ExceptHandler) for n in ast.walk(handler)}
    sites = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "append"
            and isinstance(node.func.value, ast.Name)
            and node.func.value.id == "errs"
        ):
            sites.append(node.lineno)
        elif (
            isinstance(node, ast.Raise)
            and id(node) not in relays
            and not any(isinstance(n, ast.Name) and n.id == "errs" for n in ast.walk(node))
        ):
            sites.append(node.lineno)
    return sorted(start + line - 1 for line in sites)


FUNCS = {"validate": PPOConfig.validate, "_convert": config._convert, "parse_overrides": config.parse_overrides}


def _lines_run(overrides) -> set[int]:
    """The lines of FUNCS that ``parse_overrides(overrides)`` runs."""
    codes = {f.__code__ for f in FUNCS.values()}
    run: set[int] = set()

    def local(frame, event, arg):
        if event == "line":
            run.add(frame.f_lineno)
        return local

    def tracer(frame, event, arg):
        return local if frame.f_code in codes else None

    old = sys.gettrace()
    sys.settrace(tracer)
    try:
        parse_overrides(overrides)
    except ValueError:
        pass
    finally:
        sys.settrace(old)
    return run


def test_every_config_error_has_a_case():
    for name, func in FUNCS.items():
        sites = _error_sites(func)
        assert len(sites) == len(CASES[name]), (
            f"config.{name} has {len(sites)} error sites (lines {sites}) but tests/test_config.py has "
            f"{len(CASES[name])} cases for it: give a new error a case"
        )
        # each case reaches exactly one of the function's error sites, and no two cases the same one
        hit = {}
        for case_id, overrides, _ in CASES[name]:
            reached = sorted(_lines_run(overrides) & set(sites))
            assert len(reached) == 1, f"case {case_id} reaches error sites {reached} of config.{name}, not exactly one"
            assert reached[0] not in hit, f"cases {hit.get(reached[0])} and {case_id} both reach config.py:{reached[0]}"
            hit[reached[0]] = case_id
        assert sorted(hit) == sites


# ---- the command line


def test_parse_cli_help_prints_every_key_and_exits_0(capsys):
    with pytest.raises(SystemExit) as info:
        parse_cli(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert all(f"  {key}=" in out for key in typing.get_type_hints(PPOConfig))


@pytest.mark.parametrize(
    "overrides", [pytest.param(o, id=i) for i, o, _ in ALL_CASES[:1] + CONVERT_CASES[:1] + PARSE_OVERRIDES_CASES]
)
def test_parse_cli_reports_a_bad_argument_in_one_line_and_exits_2(overrides, capsys):
    with pytest.raises(SystemExit) as info:
        parse_cli(overrides)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.endswith(" (see --help)\n") and err.count("\n") == 1


def test_parse_cli_returns_the_config():
    assert parse_cli(["total_frames=4096", "progress=false"]) == parse_overrides(
        ["total_frames=4096", "progress=false"]
    )


# ---- the task's PPO settings


@pytest.mark.parametrize("env", ["montezuma", "multiroom", "fetch_pick_and_place", "hand_manipulate_block"])
def test_ppo_keys_left_at_none_take_the_tasks_settings_and_given_ones_stay(env):
    from torchrl_adventurer.envs.factory import PPO_DEFAULTS, task_spec

    family = task_spec(env).family
    cfg = parse_overrides([f"env={env}"])
    assert {k: getattr(cfg, k) for k in config.TASK_KEYS} == PPO_DEFAULTS[family]
    assert dataclasses.asdict(cfg)["gamma_ext"] == PPO_DEFAULTS[family]["gamma_ext"]  # config.json records the value
    given = parse_overrides([f"env={env}", "gamma_ext=0.5", "ppo_epochs=3", "policy_obs_norm=false"])
    assert (given.gamma_ext, given.ppo_epochs, given.policy_obs_norm) == (0.5, 3, False)
    assert given.lr == PPO_DEFAULTS[family]["lr"]  # the keys not given still follow the task
    assert PPO_DEFAULTS["robotics"]["gamma_ext"] != PPO_DEFAULTS["atari"]["gamma_ext"]  # the families do differ


def test_the_config_reference_names_each_familys_ppo_setting():
    help_text = config.config_help()
    assert "gamma_ext=none  (float or none)  discount of the extrinsic reward; none: the task's (" in help_text
    line = next(line for line in help_text.splitlines() if line.startswith("  clip_epsilon="))
    assert line.endswith("none: the task's (atari and minigrid 0.1, robotics 0.2)")
