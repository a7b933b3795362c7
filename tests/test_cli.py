import subprocess
import sys

import pytest

from edgemocap.cli import SUBCOMMANDS, main


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    assert command in capsys.readouterr().out


def test_bad_usage_exits_2():
    run = subprocess.run([sys.executable, "-m", "edgemocap", "no-such-command"],
                         capture_output=True, text=True)
    assert run.returncode == 2
    run = subprocess.run([sys.executable, "-m", "edgemocap", "convert"], capture_output=True,
                         text=True)
    assert run.returncode == 2 and "required" in run.stderr
    run = subprocess.run([sys.executable, "-m", "edgemocap"], capture_output=True, text=True)
    assert run.returncode == 2 and "demo" in run.stdout


@pytest.mark.parametrize("tpose", [False, True])
def test_train_forest_fits_each_tree_on_its_own_views(tmp_path, tpose, capsys):
    from edgemocap.forest.model import load_forest

    out = tmp_path / "forest.npz"
    args = ["train-forest", "--views", "6", "--trees", "2", "--pixels-per-view", "150",
            "--depth", "6", "--features", "40", "-o", str(out)] + (["--tpose"] if tpose else [])
    assert main(args) == 0
    forest = load_forest(out)
    assert forest.n_trees == 2 and forest.depth() <= 6
    meta = forest.meta
    assert meta["view_seeds"] == [0, 1000] and meta["views_per_tree"] and meta["n_images"] == 12
    assert meta["tpose_only"] is tpose
    assert "2 trees" in capsys.readouterr().out
    assert main(["train-forest", "--views", "0", "-o", str(out)]) == 2
