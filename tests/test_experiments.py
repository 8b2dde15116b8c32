"""Every experiment config composes and passes validation; collect.expert overrides are checked."""

from __future__ import annotations

import pytest

from egg_agent.cli import conf_dir
from egg_agent.config import validate
from egg_agent.errors import ConfigError
from tests.helpers import compose_train

EXPERIMENTS = sorted(p.stem for p in (conf_dir() / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_validates(name):
    cfg = compose_train(f"+experiment={name}")
    validate(cfg)
    assert cfg.name == name


def test_demo_experiments_use_a_consistent_start():
    from envs.expert import expert_config

    for name in ("quickstart", "paper_cpu"):
        ex = expert_config(dict(compose_train(f"+experiment={name}").collect.expert))
        lo, hi = ex.approach_angle_deg
        assert hi - lo <= 30 and ex.rim_direction in (-1, 1) and ex.rim_circles[0] == ex.rim_circles[1]
        assert ex.stroke_pattern == "rose"  # the regular stroke pattern (the egg decides only when to finish)


@pytest.mark.parametrize("override,needle", [
    ("+collect.expert.no_such_field=1", "collect.expert"),
    ("+collect.expert.approach_angle_deg=[10]", "collect.expert.approach_angle_deg"),
    ("+collect.expert.rim_direction=2", "collect.expert.rim_direction"),
    ("+collect.expert.speed=fast", "collect.expert.speed"),
    ("+collect.expert.stroke_pattern=spiral", "collect.expert.stroke_pattern"),
])
def test_bad_expert_override_is_a_config_error(override, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        validate(compose_train(override))


@pytest.mark.parametrize("base,ablation", [("paper", "no_attention"), ("paper_cpu", "no_attention_cpu")])
def test_attention_ablation_differs_only_in_the_gate(base, ablation):
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train(f"+experiment={base}"))
    b = OmegaConf.to_container(compose_train(f"+experiment={ablation}"))
    assert a["model"].pop("attention") is True and b["model"].pop("attention") is False
    assert (a.pop("name"), b.pop("name")) == (base, ablation)
    assert a == b  # same demos, sizes, feedback rates, epochs and evaluation


def test_constant_gate_ablation_differs_only_in_the_constant():
    """const_attention_high_cpu = no_attention_high_cpu with A = 0.5037 (about sigmoid(1/68), Eq. 4's mean
    over 68 IO dims) instead of 1."""
    import math

    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train("+experiment=no_attention_high_cpu"))
    b = OmegaConf.to_container(compose_train("+experiment=const_attention_high_cpu"))
    assert a["model"]["attention"] is False and b["model"]["attention"] is False
    assert a["model"].pop("fixed_attention") == 1.0
    c = b["model"].pop("fixed_attention")
    assert abs(c - 1.0 / (1.0 + math.exp(-1.0 / 68))) < 1e-4
    assert (a.pop("name"), b.pop("name")) == ("no_attention_high_cpu", "const_attention_high_cpu")
    assert a == b


def test_quickstart_exit_time_is_the_quickstart_with_the_timed_exit_flag():
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train("+experiment=quickstart"))
    b = OmegaConf.to_container(compose_train("+experiment=quickstart_exit_time"))
    assert (a["model"].pop("exit_flag"), a["model"].pop("exit_detector_time")) == (False, False)
    assert (b["model"].pop("exit_flag"), b["model"].pop("exit_detector_time")) == (True, True)
    assert (a.pop("name"), b.pop("name")) == ("quickstart", "quickstart_exit_time")
    assert a == b


@pytest.mark.parametrize("base,rung,path,value", [
    ("dagger_cpu", "dart_cpu", ("collect", "command_noise"), 0.02),
    ("dagger_cpu", "image_weight_cpu", ("train", "loss_weights"), {"image": 0.1}),
    ("dagger_cpu", "exit_weight_cpu", ("train", "phase_weights"), {"return": 10.0}),
    ("dagger_cpu", "demos96_cpu", ("collect", "trials"), 12),
    ("dagger_cpu", "exit_flag_cpu", ("model", "exit_flag"), True),
    ("dart_cpu", "dart_hold_cpu", ("train", "end_hold_steps"), 20),
    ("dagger_cpu", "select_cpu", ("train", "select"), {"every": 2500, "trials": 2, "workers": 2, "stages": ["policy"]}),
    ("exit_flag_cpu", "exit_relabel_cpu", ("train", "exit_relabel"),
     {"trials": 2, "workers": 2, "doneness": 0.99, "rounds": 1, "rule": "doneness"}),
    ("exit_relabel_cpu", "exit_relabel2_cpu", ("train", "exit_relabel"),
     {"trials": 2, "workers": 2, "doneness": 0.99, "rounds": 2, "rule": "doneness"}),
    ("exit_relabel_cpu", "exit_relabel_noraw_cpu", ("train", "exit_relabel"),
     {"trials": 2, "workers": 2, "doneness": 0.99, "rounds": 1, "rule": "no_raw"}),
    ("exit_flag_cpu", "exit_flag_time_cpu", ("model", "exit_detector_time"), True),
    ("exit_relabel_cpu", "exit_relabel_time_cpu", ("model", "exit_detector_time"), True),
])
def test_ladder_rungs_differ_from_the_rung_below_in_one_key(base, rung, path, value):
    """Issue 18's rungs: dagger_cpu's MTRNN stage (no DAgger rounds, sensors clipped) plus one change each."""
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train(f"+experiment={base}", "train.stages=[cae,features,mtrnn]"))
    b = OmegaConf.to_container(compose_train(f"+experiment={rung}"))
    assert b["data"]["out_of_range"] == "clip" and b["train"]["stages"] == ["cae", "features", "mtrnn"]
    group, key = path
    assert b[group][key] == value and a[group][key] != value
    a[group].pop(key), b[group].pop(key)
    a["train"].pop("dagger"), b["train"].pop("dagger")
    assert (a.pop("name"), b.pop("name")) == (base, rung)
    assert a == b  # same demos design, CAEs, attention, feedback, epochs and evaluation


@pytest.mark.parametrize("base,ablation,feedback", [
    ("paper", "feedback_low", (0.4, 0.2)), ("paper", "feedback_high", (0.95, 0.9)),
    ("paper_cpu", "feedback_low_cpu", (0.4, 0.2)), ("paper_cpu", "feedback_high_cpu", (0.95, 0.9)),
])
def test_feedback_ablation_differs_only_in_the_rates(base, ablation, feedback):
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train(f"+experiment={base}"))
    b = OmegaConf.to_container(compose_train(f"+experiment={ablation}"))
    motor, others = feedback
    assert a["model"].pop("feedback") == {"motor": 0.8, "torque": 0.6, "tactile": 0.6, "image": 0.6}
    assert b["model"].pop("feedback") == {"motor": motor, "torque": others, "tactile": others, "image": others}
    assert (a.pop("name"), b.pop("name")) == (base, ablation)
    assert a == b  # same demos, sizes, attention, epochs and evaluation


@pytest.mark.parametrize("override,needle", [
    ("collect.command_noise=-0.1", "collect.command_noise"),
    ("collect.command_noise_corr=1.0", "collect.command_noise_corr"),
    ("collect.random_duration=[5,2]", "collect.random_duration"),
])
def test_bad_command_noise_is_a_config_error(override, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        validate(compose_train(override))


@pytest.mark.parametrize("overrides", [
    ["train.select.stages=[dagger,mtrnn]"],  # not a stage name of train.select
    ["train.select.every=5", "train.select.stages=[dagger]"],  # no dagger stage to select in
])
def test_bad_select_stages_are_config_errors(overrides):
    with pytest.raises(ConfigError, match=r"train\.select\.stages"):
        validate(compose_train(*overrides))


def test_dagger_exit_time_is_exit_flag_time_with_dagger_cpus_rounds():
    """Issue 18: the timed exit flag's recipe with dagger_cpu's DAgger stage (its rounds, betas, epochs)."""
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train("+experiment=exit_flag_time_cpu"))
    b = OmegaConf.to_container(compose_train("+experiment=dagger_exit_time_cpu"))
    d = OmegaConf.to_container(compose_train("+experiment=dagger_cpu"))
    assert a["train"].pop("stages") == ["cae", "features", "mtrnn"]
    assert b["train"].pop("stages") == d["train"]["stages"] == ["cae", "features", "mtrnn", "dagger"]
    assert b["train"]["dagger"] == d["train"]["dagger"] != a["train"]["dagger"]
    assert b["model"]["exit_detector_time"] is True and d["model"]["exit_flag"] is False
    a["train"].pop("dagger"), b["train"].pop("dagger")
    assert (a.pop("name"), b.pop("name")) == ("exit_flag_time_cpu", "dagger_exit_time_cpu")
    assert a == b


def test_dagger_exit_sync_is_dagger_exit_time_with_the_policys_exit():
    """Issue 18: dagger_exit_time_cpu with the relabeller's exit synced to the policy's flag, nothing else."""
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train("+experiment=dagger_exit_time_cpu"))
    b = OmegaConf.to_container(compose_train("+experiment=dagger_exit_sync_cpu"))
    assert (a["train"]["dagger"].pop("exit_from"), b["train"]["dagger"].pop("exit_from")) == ("expert", "policy")
    assert (a.pop("name"), b.pop("name")) == ("dagger_exit_time_cpu", "dagger_exit_sync_cpu")
    assert a == b


@pytest.mark.parametrize("base,rung,group,key,values", [
    # issues 18/19: every demo extended by 20 held home steps
    ("bc_rnn_exit_time_cpu", "bc_rnn_exit_hold_cpu", "train", "end_hold_steps", (0, 20)),
    # issue 18: the exit flag set at the latest at the demos' latest way-home step
    ("bc_rnn_exit_hold_cpu", "bc_rnn_exit_deadline_cpu", "model", "exit_deadline", (False, True)),
])
def test_bc_rnn_exit_rungs_differ_from_their_base_in_one_key(base, rung, group, key, values):
    """Each BC-RNN exit rung is its base with one key changed, nothing else."""
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train(f"+experiment={base}"))
    b = OmegaConf.to_container(compose_train(f"+experiment={rung}"))
    assert (a[group].pop(key), b[group].pop(key)) == values
    assert (a.pop("name"), b.pop("name")) == (base, rung)
    assert a == b


def test_make_demos_recipe_is_the_best_rows_remedies_at_the_quickstart_size():
    """Issue 18: quickstart_bc_rnn_exit_hold is quickstart_exit_time with bc_rnn_exit_hold_cpu's other remedies
    (BC-RNN, clipped sensors, 20 held home steps); quickstart_bc_rnn_exit_deadline adds the exit's deadline and
    16 demos, and is what `demo` runs by default."""
    from omegaconf import OmegaConf

    from egg_agent.cli import DEFAULT_EXPERIMENT

    q = OmegaConf.to_container(compose_train("+experiment=quickstart_exit_time"))
    h = OmegaConf.to_container(compose_train("+experiment=quickstart_bc_rnn_exit_hold"))
    d = OmegaConf.to_container(compose_train("+experiment=quickstart_bc_rnn_exit_deadline"))
    cpu = OmegaConf.to_container(compose_train("+experiment=bc_rnn_exit_hold_cpu"))
    assert (q["policy"]["name"], h["policy"]) == ("mtrnn", cpu["policy"])
    assert (q["data"].pop("out_of_range"), h["data"].pop("out_of_range")) == ("keep", "clip")
    assert (q["train"].pop("end_hold_steps"), h["train"].pop("end_hold_steps")) == (0, 20)
    for c in (q, h):
        c.pop("policy")
    assert (q.pop("name"), h.pop("name")) == ("quickstart_exit_time", "quickstart_bc_rnn_exit_hold")
    assert q == h
    h = OmegaConf.to_container(compose_train("+experiment=quickstart_bc_rnn_exit_hold"))
    assert (h["collect"].pop("trials"), d["collect"].pop("trials")) == (2, 4)
    assert (h["model"].pop("exit_deadline"), d["model"].pop("exit_deadline")) == (False, True)
    assert (h.pop("name"), d.pop("name")) == ("quickstart_bc_rnn_exit_hold", "quickstart_bc_rnn_exit_deadline")
    assert h == d
    assert DEFAULT_EXPERIMENT["demo"] == "quickstart_bc_rnn_exit_deadline"


@pytest.mark.parametrize("base,rung,policy,relabel_trials,timed", [
    ("exit_relabel_cpu", "bc_rnn_exit_cpu", "bc_rnn", 2, False),  # clip, exit flag, the detector relabelled on rollouts
    ("exit_flag_time_cpu", "bc_rnn_exit_time_cpu", "bc_rnn", 0, True),  # clip, exit flag, the timed detector on the demos
    ("exit_flag_time_cpu", "act_exit_time_cpu", "act", 0, True),  # the same for ACT
])
def test_other_policies_rungs_differ_from_their_mtrnn_rung_only_in_the_policy(base, rung, policy, relabel_trials, timed):
    """Issue 19: BC-RNN and ACT with the MTRNN's closed-loop remedies."""
    from omegaconf import OmegaConf

    a = OmegaConf.to_container(compose_train(f"+experiment={base}"))
    b = OmegaConf.to_container(compose_train(f"+experiment={rung}"))
    assert (a["policy"].pop("name"), b["policy"].pop("name")) == ("mtrnn", policy)
    assert b["model"]["exit_flag"] is True and b["train"]["exit_relabel"]["trials"] == relabel_trials
    assert b["model"]["exit_detector_time"] is timed
    assert (a.pop("name"), b.pop("name")) == (base, rung)
    assert a == b
