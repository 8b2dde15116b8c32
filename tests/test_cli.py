"""The command line: help, config errors (one line, exit 2), the smoke run from another directory."""

from __future__ import annotations

import pytest
import torch

from tests.conftest import run_cli


def test_help_lists_working_commands(tmp_path):
    r = run_cli("--help", cwd=tmp_path)
    assert r.returncode == 0
    assert "train" in r.stdout and "usage: python -m egg_agent COMMAND" in r.stdout


def test_unknown_command_exit_2(tmp_path):
    r = run_cli("fly", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "unknown command 'fly'" in r.stderr


def _one_line_error(r, *needles):
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    assert "Traceback" not in r.stderr


def test_config_errors_are_one_line(tmp_path, monkeypatch, capsys):
    # the process's contract once (exit status 2, one line on stderr) ...
    _one_line_error(run_cli("train", "+experiment=smoke", "model.feedback.motor=1.5", cwd=tmp_path),
                    "model.feedback.motor", "[0, 1]", "1.5")
    # ... and the same entry point in process for the rest (the checks run before any work: no process needed)
    from types import SimpleNamespace

    from egg_agent.cli import main

    monkeypatch.chdir(tmp_path)

    def in_process(*argv):
        with pytest.raises(SystemExit) as exit_:
            main(list(argv))
        return SimpleNamespace(returncode=exit_.value.code, stderr=capsys.readouterr().err)

    _one_line_error(in_process("train", "train.mtrnn_epochs=many"), "train.mtrnn_epochs")
    _one_line_error(in_process("train", "model.nonsense=3"), "nonsense")
    _one_line_error(in_process("train", "-m", "seed=0,1", "model.feedback.image=-0.1"), "model.feedback.image")
    _one_line_error(in_process("train", "+experiment=does_not_exist"), "does_not_exist")
    _one_line_error(in_process("collect", "collect.mode=teleop"), "collect.mode", "teleop")
    _one_line_error(in_process("train", "train.cae_frame_stride=0"), "train.cae_frame_stride")
    _one_line_error(in_process("train", "train.input_noise=-1"), "train.input_noise")
    _one_line_error(in_process("train", "train.motor_target=velocity"), "train.motor_target", "velocity")
    _one_line_error(in_process("evaluate", "eval.safety.max_step_rad=-0.1"), "eval.safety.max_step_rad")
    assert not (tmp_path / "outputs").exists()  # nothing was started


def test_bad_data_path_is_one_line(tmp_path):
    _one_line_error(run_cli("train", "data.paths=[/nonexistent/log]", cwd=tmp_path), "/nonexistent/log")


def test_smoke_train_from_another_directory(tmp_path, real_logs):
    # also the CPU options: half the CAE frames per epoch, noisy MTRNN inputs
    r = run_cli("train", "+experiment=smoke", "train.cae_frame_stride=2", "train.input_noise=0.05", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    run_dir = r.run_dir
    assert run_dir.is_relative_to(tmp_path / "outputs")
    s = r.summary
    assert s["stages"] == ["cae", "features", "mtrnn"] and s["epochs"]["mtrnn"] == 4
    assert s["io_dim"] == 68  # sensors + the paper's 20 + 30 CAE features
    assert set(s["final_loss"]["mtrnn"]) >= {"total", "motor", "torque", "tactile", "image"}
    ck = torch.load(s["checkpoint"], weights_only=True)
    assert ck["stage"] == "done" and "model" in ck and "normalizer" in ck
    assert "530 sensor rows vs 529 image rows" in r.stderr  # the log quirk is reported


def test_shorthand_paths_reach_their_nodes(tmp_path):
    # `evaluate checkpoint=X` -> eval.checkpoint, `report PATH` -> report.path (quoted for Hydra)
    _one_line_error(run_cli("evaluate", f"checkpoint={tmp_path}/no=such,run", cwd=tmp_path), "no=such,run")
    _one_line_error(run_cli("report", str(tmp_path / "missing sweep"), cwd=tmp_path), "report.path", "missing sweep")
