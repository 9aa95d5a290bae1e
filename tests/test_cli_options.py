"""Every config field is a command-line option whose default is the dataclass's own, and a value given on
the command line reaches the config the command runs with (defaults and help are written once, in the
dataclasses; cli/options.py turns them into options)."""

from __future__ import annotations

import dataclasses
import json
import re
import types
import typing

import pytest
import typer
from typer.testing import CliRunner

from cli.collect_cmd import collect_command
from cli.eval_cmd import eval_command
from cli.main import app
from cli.options import RolloutOptions, build_configs, from_cli, to_cli
from cli.pretrain_cmd import eval_wm_command, pretrain_command
from dwmp_data.errors import UsageError
from dwmp_data.features import DEPTH_KEY
from dwmp_data.teachers.exploration import parse_levels
from dwmp_models.config import EvalConfig, PretrainConfig, WorldModelConfig

COMMANDS = {"pretrain": pretrain_command, "eval-wm": eval_wm_command, "collect": collect_command, "eval": eval_command}
REQUIRED = {"pretrain": ["--dataset", "d"], "eval-wm": ["--checkpoint", "c", "--dataset", "d"], "collect": [], "eval": []}

#: Fields that are on purpose no option (command, group, field); each group states its reason too.
EXEMPT = {
    ("pretrain", "model", "depth_shape"),  # data, not a hyperparameter: read from the dataset's depth feature
    ("pretrain", "val", "part"),  # validation scores the held-out episodes
    ("pretrain", "val", "val_fraction"),  # the held-out share is training's --val-fraction
    ("eval-wm", "cfg", "val_fraction"),  # read from the checkpoint
    ("collect", "rollout", "depth"),  # a dataset records depth, so collect always renders it
}
#: Where a command's default differs from the dataclass on purpose.
OWN_DEFAULTS = {
    ("collect", "rollout", "exploration"): "all",
    ("collect", "rollout", "contact_terminates"): True,  # the paper's Phase 1 resets at a collision
    ("eval-wm", "cfg", "part"): "all",
}
#: Where a command explains its own default in its own help text.
OWN_HELPS = {("collect", "rollout", "contact_terminates"), ("eval", "rollout", "contact_terminates")}
#: A valid value, different from every default, for each field a number or flag cannot be derived for.
OTHER = {
    "kind": "vae",
    "device": "cuda",
    "part": "train",
    "policy": "teacher:ppo",
    "scenes": "bar,ceil",
    "split": "unseen",
    "exploration": "0,1",
    "channels": "4,8",
    "families": "ceil,bar",
    "splits": "seen",
}


def click_command(name: str):
    return typer.main.get_command(app).commands[name]


def option_fields(name: str):
    for key, g in COMMANDS[name].option_groups.items():
        for f in dataclasses.fields(g.cls):
            yield key, g, f


def other_value(g, f) -> tuple[list[str], object]:
    """Command-line words setting field ``f`` to a non-default value, and that value as the config holds it."""
    default, tp = g.default(f), type(g.default(f))
    if f.name in OTHER:
        text = OTHER[f.name]
        return [g.option(f), text], from_cli(text, _hint(g, f), g.option(f))
    if tp is bool:
        return [g.option(f) if not default else f"--no-{g.option(f)[2:]}"], not default
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    value = (lo + hi) / 2 if hi is not None else default * 2 + 1
    value = tp(value) if tp is int else value
    assert value != default and (lo is None or value >= lo)
    return [g.option(f), str(value)], value


def _hint(g, f):
    return typing.get_type_hints(g.cls)[f.name]


@pytest.mark.parametrize("name", COMMANDS)
def test_every_field_is_an_option_with_the_dataclass_default(name):
    params = {p.name: p for p in click_command(name).params}
    ctx = click_command(name).make_context(name, list(REQUIRED[name]))
    configs = build_configs(COMMANDS[name].option_groups, ctx.params)
    seen_exempt, seen_own = set(), {}
    for key, g, f in option_fields(name):
        if (name, key, f.name) in EXEMPT:
            assert g.omit.get(f.name), f"{name}: {f.name} is exempt here but an option there"
            seen_exempt.add((name, key, f.name))
            continue
        assert f.name not in g.omit, f"{name}: {key}.{f.name} is omitted; add it to EXEMPT with its reason if on purpose"
        p = params[g.param(f)]
        assert g.option(f) in p.opts and p.help == g.help(f)
        assert (p.help != f.metadata["help"]) == ((name, key, f.name) in OWN_HELPS), f"{name}: {g.option(f)} help"
        want = OWN_DEFAULTS.get((name, key, f.name), f.default)
        if (name, key, f.name) in OWN_DEFAULTS:
            seen_own[(name, key, f.name)] = want
            assert want != f.default
        assert getattr(configs[key], f.name) == want, f"{name} {g.option(f)}"
        assert p.default == to_cli(want, _hint(g, f))
    assert seen_exempt == {e for e in EXEMPT if e[0] == name}
    assert seen_own == {k: v for k, v in OWN_DEFAULTS.items() if k[0] == name}


@pytest.mark.parametrize("name", COMMANDS)
def test_a_value_given_reaches_the_config(name):
    args, want = list(REQUIRED[name]), {}
    for key, g, f in option_fields(name):
        if f.name not in g.omit:
            words, value = other_value(g, f)
            args += words
            want[(key, f.name)] = value
    ctx = click_command(name).make_context(name, args)
    configs = build_configs(COMMANDS[name].option_groups, ctx.params)
    for (key, field), value in want.items():
        assert getattr(configs[key], field) == value, (name, key, field)


def test_pretrain_runs_with_the_configs_and_the_datasets_depth_shape(tmp_path, monkeypatch):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"features": {DEPTH_KEY: {"shape": [32, 48, 1]}}}))
    seen = {}

    def fake_pretrain(dataset, out, mcfg, tcfg, ecfg, **kw):
        seen.update(mcfg=mcfg, tcfg=tcfg, ecfg=ecfg)
        return {"step": tcfg.steps, "val": {}}

    monkeypatch.setattr("dwmp_models.pretrain.pretrain", fake_pretrain)
    args = [
        "pretrain",
        "--dataset",
        str(tmp_path),
        "--out",
        str(tmp_path / "run"),
        "--model",
        "dreamer",
        "--w-pred",
        "0.5",
        "--koopman-grad-from-vis",
        "--val-fraction",
        "0.25",
        "--val-horizon",
        "4",
        "--families",
        "ceil",
    ]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    m, t, e = seen["mcfg"], seen["tcfg"], seen["ecfg"]
    assert (m.kind, m.w_pred, m.koopman_grad_from_vis, m.depth_shape) == ("dreamer", 0.5, True, (32, 48))
    assert (t.val_fraction, t.families, e.val_fraction, e.horizon, e.part) == (0.25, ("ceil",), 0.25, 4, "val")


def test_collect_and_eval_share_the_rollout_options(tmp_path, monkeypatch):
    seen = {}

    def fake_collect(plan, episodes, factory, env_cfg, workers, path, repo_id, **kw):
        seen.update(plan=plan, factory=factory, env_cfg=env_cfg)
        return types.SimpleNamespace(skipped=0, written=0, frames=0, interrupted=False, total=0)

    monkeypatch.setattr("cli.collect_cmd.collect_to_dataset", fake_collect)
    args = [
        "collect",
        "--root",
        str(tmp_path),
        "--scenes",
        "bar",
        "--split",
        "unseen",
        "--seed",
        "3",
        "--difficulty",
        "0.5",
        "--policy",
        "teacher:ppo",
        "--no-depth-noise",
        "--depth-latency",
        "--no-contact-terminates",
    ]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    plan, env = seen["plan"], seen["env_cfg"]
    assert (plan.families, plan.split, plan.seed, plan.difficulty) == (("bar",), "unseen", 3, 0.5)
    assert not env.depth.noise.enabled and env.depth.noise.latency_frames == 1 and not env.contact_terminates and env.render_depth
    assert seen["factory"].args[0].walking_policy == "ppo" and seen["factory"].args[1] == parse_levels(
        "all"
    )  # collect's own default
    collect, evaluate = (click_command(n) for n in ("collect", "eval"))
    shared = {f.name for f in dataclasses.fields(RolloutOptions)} - {"depth"}
    assert shared <= {p.name for p in collect.params} and shared | {"depth"} <= {p.name for p in evaluate.params}


def test_bad_lists_are_usage_errors():
    hint = _hint(COMMANDS["pretrain"].option_groups["model"], WorldModelConfig.__dataclass_fields__["channels"])
    assert from_cli("8, 16,32", hint, "--channels") == (8, 16, 32)
    with pytest.raises(UsageError, match="--channels"):
        from_cli("8,x", hint, "--channels")
    with pytest.raises(UsageError, match="one or more"):
        from_cli(",", hint, "--channels")
    assert from_cli("", tuple[str, ...] | None, "--families") is None
    with pytest.raises(UsageError, match="2 comma-separated"):
        from_cli("64", tuple[int, int], "--shape")


@pytest.mark.parametrize("name", COMMANDS)
def test_help_explains_every_option(name):
    r = CliRunner().invoke(app, [name, "--help"], env={"COLUMNS": "250", "TERMINAL_WIDTH": "250"})
    assert r.exit_code == 0
    for p in click_command(name).params:
        assert p.help, f"{name}: {p.opts} has no help"
        for opt in (*p.opts, *p.secondary_opts):
            assert opt in r.output, f"{name} --help lacks {opt}"


def test_library_callers_get_the_same_ranges():
    with pytest.raises(UsageError, match="steps must be >= 1, got 0"):
        PretrainConfig(steps=0)
    with pytest.raises(UsageError, match=r"kl_balance must be in \[0.0, 1.0\]"):
        WorldModelConfig(kl_balance=1.5)
    with pytest.raises(UsageError, match="unknown part 'test'"):
        EvalConfig(part="test")
    with pytest.raises(UsageError, match="unknown split"):
        RolloutOptions(split="train")


def test_with_overrides_sets_nested_teacher_settings_by_their_types():
    from dwmp_data.settings import with_overrides
    from dwmp_data.teachers.bar_search import BarSearchConfig
    from dwmp_data.teachers.teacher import TeacherConfig

    base = TeacherConfig(bar_residual="bar_wip", bar_search=BarSearchConfig())
    cfg = with_overrides(base, ["planner.crouch_lead=0.8", "residual.after=0.4", "bar_search.horizon=450", "bar_search.cut=no"])
    assert (cfg.planner.crouch_lead, cfg.residual.after, cfg.bar_search.horizon, cfg.bar_search.cut) == (0.8, 0.4, 450, False)
    assert isinstance(cfg.bar_search.horizon, int)
    assert base.residual.after == 0.6 and base.bar_search.horizon == BarSearchConfig().horizon  # the original is untouched
    assert with_overrides(base, []) is base


@pytest.mark.parametrize(
    "pair, says",
    [
        ("planner.nope=1", "PlannerConfig has no setting 'nope'"),
        ("planner=1", "planner is a config"),
        ("planner.lead=abc", "lead takes a float"),
        ("bar_search.cut=maybe", "cut takes a bool"),
        ("bar_search.horizon=0", "horizon must be >= 1"),  # the config's own range check
        ("residual.after", "expected PATH=VALUE"),
    ],
)
def test_with_overrides_refuses_what_it_cannot_set_by_name(pair, says):
    from dwmp_data.settings import with_overrides
    from dwmp_data.teachers.bar_search import BarSearchConfig
    from dwmp_data.teachers.teacher import TeacherConfig

    with pytest.raises(UsageError, match=re.escape(says)):
        with_overrides(TeacherConfig(bar_residual="bar_wip", bar_search=BarSearchConfig()), [pair])


def test_a_search_setting_needs_a_searching_teacher():
    from dwmp_data.settings import with_overrides
    from dwmp_data.teachers.teacher import TeacherConfig

    with pytest.raises(UsageError, match="bar_search is None"):
        with_overrides(TeacherConfig(), ["bar_search.horizon=450"])
