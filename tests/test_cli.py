"""The command line: help texts and one-line errors with a non-zero exit."""

import pytest

from torchcbf.cli import main


@pytest.mark.parametrize("command", ["reproduce", "evaluate", "benchmark"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "--out" in capsys.readouterr().out


def test_unwritable_output_directory(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--out", str(blocker / "sub")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "output directory" in err[-1]
    assert "Traceback" not in "\n".join(err)


def test_bad_torque_scale(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--out", str(tmp_path), "--torque-scale", "-1"])
    assert exc.value.code == 2
    assert "torque-scale" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--episodes", "--workers"])
def test_evaluate_rejects_zero_counts(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--out", str(tmp_path), flag, "0"])
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err
