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


@pytest.mark.parametrize("value", ["-1", "inf", "nan"])
def test_bad_torque_scale(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--out", str(tmp_path), "--torque-scale", value])
    assert exc.value.code == 2
    assert "torque-scale" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["reproduce", "evaluate", "sweep", "tune"])
def test_negative_seed_is_refused(command, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--out", str(tmp_path), "--seed", "-1"])
    assert exc.value.code == 2
    assert "--seed" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--episodes", "--workers"])
def test_evaluate_rejects_zero_counts(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--out", str(tmp_path), flag, "0"])
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err


def test_version(capsys):
    import importlib.metadata

    import torchcbf

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"torchcbf {torchcbf.__version__}"
    # The package's version and the installed metadata agree.
    assert torchcbf.__version__ == importlib.metadata.version("torchcbf")


def _evaluate_help(capsys) -> str:
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_evaluate_help_lists_the_names_methods_accepts(capsys):
    from torchcbf.apps.evaluation import DEFAULT_METHODS, EVALUATION_METHODS
    from torchcbf.cli import build_parser

    text = _evaluate_help(capsys)
    # Printed whole (no line break inside a hyphenated name) ...
    assert f"(default: {','.join(DEFAULT_METHODS)})" in text
    for name in EVALUATION_METHODS:
        assert name in text
    # ... and the printed default list is what --methods takes.
    default = text.split("(default: ")[1].split(")")[0]
    args = build_parser().parse_args(["evaluate", "--out", ".", "--methods", default])
    assert args.methods == ",".join(DEFAULT_METHODS)


def test_evaluate_help_percent(capsys):
    text = _evaluate_help(capsys)
    assert "95% Wilson interval" in text
    assert "%%" not in text


def test_evaluate_rejects_unknown_method(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(
            ["evaluate", "--out", str(tmp_path), "--methods", "hocbf,gp-p-hocbf lam=0"]
        )
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--methods" in err
    assert "unknown method(s) gp-p-hocbf lam=0" in err
    assert "gp-p-hocbf-lam0" in err  # the accepted names are listed


def test_evaluation_method_table_is_the_evaluations():
    # The command line reads the torch-free table; the evaluation runs the same.
    from torchcbf.apps import evaluation as evaluate
    from torchcbf.experiments import evaluation_methods

    assert evaluate.EVALUATION_METHODS == evaluation_methods.EVALUATION_METHODS
    assert evaluate.DEFAULT_METHODS == evaluation_methods.DEFAULT_METHODS


def test_benchmark_out_is_checked_before_the_run(tmp_path, capsys):
    # a directory, or a file below a plain file (no directory can hold it):
    # refused at once (main returns 2 with one line; SystemExit is argparse's)
    assert main(["benchmark", "--quick", "--only", "gp", "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = str(blocker / "b.json")
    assert main(["benchmark", "--quick", "--only", "gp", "--out", out]) == 2
    assert "cannot write" in capsys.readouterr().err
