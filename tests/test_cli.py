"""The rpt-torchrl command."""

import numpy as np
from PIL import Image

from rpt_torchrl.cli import main


def test_render_writes_a_contact_sheet(tmp_path):
    out = tmp_path / "frames.png"
    assert main(["render", "--task", "pick", "--out", str(out), "--image-size", "32", "--columns", "4"]) == 0
    image = np.asarray(Image.open(out))
    # 3 camera rows of 32 px (+ 2 px gaps), 4 columns of 32 px.
    assert image.shape == (3 * 32 + 4, 4 * 32 + 6, 3)
    assert image.std() > 10  # not a blank picture


def test_render_rejects_a_bad_camera(tmp_path, capsys):
    code = main(["render", "--task", "pick", "--out", str(tmp_path / "x.png"), "--cameras", "hand,top"])
    assert code == 2
    assert "allowed: ['hand', 'left', 'right']" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


# --- the parser: cheap to build, every option explained, defaults and choices from the library ---

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import types  # noqa: E402

import pytest  # noqa: E402

from rpt_torchrl import cli  # noqa: E402


def _run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)


def test_building_the_parser_and_the_top_level_help_import_neither_torch_nor_mujoco():
    done = _run_python(
        "import contextlib, io, sys\n"
        "from rpt_torchrl.cli import build_parser, main\n"
        "build_parser().format_help()\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        "    main(['--help'])\n"
        "assert 'pretrain-vision' in out.getvalue()\n"
        "heavy = sorted(m for m in ('torch', 'mujoco', 'dm_control', 'torchrl') if m in sys.modules)\n"
        "print('heavy:', heavy)\n")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "heavy: []" in done.stdout


def test_importing_the_environments_still_loads_torch_before_mujoco():
    done = _run_python("import sys, rpt_torchrl.envs\n"
                       "order = list(sys.modules)\n"
                       "print(order.index('torch') < min(order.index('mujoco'), order.index('dm_control')))\n")
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "True"


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_option_has_help_that_shows_its_default_and_no_restructured_text():
    texts = [cli.build_parser().format_help()]
    for name, parser in _subcommands().items():
        texts.append(parser.format_help())  # declares the subcommand's options
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"{name} {action.option_strings} has no help"
            shown = parser._get_formatter()._expand_help(action) if action.help else ""
            if not action.required:
                assert "default" in shown, f"{name} {action.option_strings}: {shown!r} shows no default"
    for text in texts:
        assert "``" not in text and ":class:" not in text, text


def test_every_task_option_takes_its_choices_from_the_task_registry(monkeypatch, tmp_path):
    from rpt_torchrl.envs import TASKS

    monkeypatch.setitem(TASKS, "wipe", object)  # a task added to the registry is a choice everywhere
    parser = cli.build_parser()
    for argv in (["render", "--out", "x.png"], ["collect", "--episodes", "1", "--out", "d"], ["pipeline"],
                 ["evaluate", "--policy", "p", "--out", "o"]):
        assert parser.parse_args([*argv, "--task", "wipe"]).task == "wipe"


def test_training_and_collection_defaults_are_the_configs_own(monkeypatch):
    import rpt_torchrl.data
    import rpt_torchrl.train.loop as loop
    import rpt_torchrl.vision.mae as mae

    train = dataclasses.asdict(loop.TrainConfig()) | {"epochs": 7, "batch_size": 5, "lr": 0.5, "logger": "none"}
    monkeypatch.setattr(loop, "TrainConfig", lambda: types.SimpleNamespace(**train))
    vision = dataclasses.asdict(mae.MAEConfig()) | {"steps": 11}
    monkeypatch.setattr(mae, "MAEConfig", lambda: types.SimpleNamespace(**vision))

    @dataclasses.dataclass
    class Collect(rpt_torchrl.data.CollectConfig):
        workers: int = 3
        image_size: int = 48

    monkeypatch.setattr(rpt_torchrl.data, "CollectConfig", Collect)
    parser = cli.build_parser()
    for argv in (["pretrain", "--data", "d", "--out", "o"],
                 ["finetune", "--data", "d", "--init", "scratch", "--out", "o"]):
        args = parser.parse_args(argv)
        assert (args.epochs, args.batch_size, args.lr, args.logger) == (7, 5, 0.5, "none")
    assert parser.parse_args(["pretrain-vision", "--data", "d", "--out", "e.pt"]).steps == 11
    args = parser.parse_args(["collect", "--task", "pick", "--episodes", "1", "--out", "d"])
    assert (args.workers, args.image_size) == (3, 48)


def test_a_bad_config_value_names_the_field_and_its_type(tmp_path, capsys):
    from rpt_torchrl.models import parse_overrides

    with pytest.raises(ValueError, match=r"--config hidden_dim=abc: hidden_dim takes an int"):
        parse_overrides(["hidden_dim=abc"])
    with pytest.raises(ValueError, match=r"mask_ratio_range takes two comma-separated floats"):
        parse_overrides(["mask_ratio_range=0.1,x"])
    assert parse_overrides(["dropout=0.1", "standardize_latents=false"]) == {"dropout": 0.1,
                                                                           "standardize_latents": False}
    code = cli.main(["finetune", "--data", str(tmp_path), "--init", "scratch", "--out", str(tmp_path / "run"),
                     "--config", "hidden_dim=abc"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err == "rpt-torchrl finetune: error: --config hidden_dim=abc: hidden_dim takes an int, e.g. hidden_dim=192."


def test_main_turns_bad_inputs_into_one_line_and_lets_bugs_through(monkeypatch, capsys):
    from rpt_torchrl.errors import CheckpointError, DatasetError, SettingsMismatchError

    def failing(error):
        def command(args):
            raise error("bad --data")
        return command

    argv = ["pretrain", "--data", "d", "--out", "o"]
    for error in (DatasetError, CheckpointError, SettingsMismatchError, ValueError):
        monkeypatch.setattr(cli, "_cmd_pretrain", failing(error))
        assert cli.main(argv) == 2
        assert capsys.readouterr().err == "rpt-torchrl pretrain: error: bad --data\n"
    monkeypatch.setattr(cli, "_cmd_pretrain", failing(KeyError))  # a programming error: its traceback shows
    with pytest.raises(KeyError):
        cli.main(argv)


def test_importing_the_environments_turns_no_deprecation_warnings_on():
    # dm_control.composer turns every DeprecationWarning on when imported; TorchRL's own then
    # filled the pipeline's output (collectors' WeightUpdaterBase subclasses).
    done = _run_python("import rpt_torchrl.envs, torchrl.collectors")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Warning" not in done.stderr, done.stderr


def test_the_command_line_hides_the_known_torchrl_notice_and_nothing_else(monkeypatch):
    import warnings

    def command(args):
        warnings.warn("SharedMemWeightSyncScheme was created without `atomic`. Workers currently ...", FutureWarning)
        warnings.warn("something else changes", FutureWarning)
        return 0

    monkeypatch.setattr(cli, "_cmd_pretrain", command)
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        assert cli.main(["pretrain", "--data", "d", "--out", "o"]) == 0
        command(None)  # outside the command line, a program importing the library sees both
    assert [str(w.message).split(".")[0] for w in shown] == [
        "something else changes", "SharedMemWeightSyncScheme was created without `atomic`", "something else changes"]
