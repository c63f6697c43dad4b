"""Logging through the `sedino_jax` logger: `-q` keeps a command's info lines off the terminal and `-v`
adds its debug lines, given before or after the command's name; used from Python, info lines still reach
stdout as they did when the library printed them."""

from __future__ import annotations

import numpy as np
import pytest
from safetensors.numpy import save_file

from sedino_jax.cli import main

TEXT_DIM, VISION_DIM = 8, 12


@pytest.fixture(scope="module")
def projection(tmp_path_factory):
    """A Talk2DINO projection (one linear layer, text 8 -> vision 12): 2 tensors, 108 values."""
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("proj") / "proj.safetensors"
    save_file({"linear_layer.weight": rng.standard_normal((VISION_DIM, TEXT_DIM)).astype(np.float32),
               "linear_layer.bias": rng.standard_normal(VISION_DIM).astype(np.float32)}, str(path))
    return path


WROTE = f"wrote aligner {TEXT_DIM}->{VISION_DIM} (tanh, 0 hidden layer(s)) to "
READ = f"read 2 tensors ({VISION_DIM * TEXT_DIM + VISION_DIM} values) from "


@pytest.mark.parametrize("where", ["", "-q before", "-q after", "-v before", "-v after"])
def test_quiet_and_verbose_on_a_command(projection, tmp_path, capsys, where):
    out = tmp_path / "phi"
    argv = ["convert", "aligner", str(projection), str(out)]
    flag, _, position = where.partition(" ")
    if flag:
        argv = [flag, *argv] if position == "before" else [*argv, flag]
    assert main(argv) == 0
    assert (out / "config.json").is_file()  # -q hides the lines, not the work
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert (f"{WROTE}{out}" in lines) == (flag != "-q")
    assert any(line == f"{READ}{projection}" for line in lines) == (flag == "-v")
    assert captured.err == ""
    if flag == "-q":
        assert captured.out == ""  # nothing at all reaches the terminal


def test_quiet_and_verbose_together_are_refused(projection, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["-q", "convert", "aligner", str(projection), str(tmp_path / "phi"), "-v"])
    assert exit_info.value.code == 2
    assert "not both" in capsys.readouterr().err and not (tmp_path / "phi").exists()


def test_library_info_lines_reach_stdout_and_debug_does_not(projection, capsys):
    from weights_conversion.state_dict import read_state_dict

    state = read_state_dict(projection)
    assert sorted(state) == ["linear_layer.bias", "linear_layer.weight"]
    assert capsys.readouterr().out == ""  # a debug line: not shown by default
    import logging

    from sedino_jax.log import get_logger

    get_logger("train.run").info("resumed from somewhere")
    get_logger("train.run").warning("a disk is nearly full")
    captured = capsys.readouterr()
    assert captured.out == "resumed from somewhere\n" and captured.err == "warning: a disk is nearly full\n"
    assert get_logger("train.run").name == "sedino_jax.train.run"
    assert logging.getLogger("sedino_jax").level == logging.INFO  # the CLI restored it after its runs
