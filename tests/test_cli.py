import subprocess
import sys

import numpy as np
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
            "--depth", "6", "--features", "40", "-o", str(out)] + (["--tpose"] if tpose else
                                                                    ["--offset-views", "3"])
    assert main(args) == 0
    forest = load_forest(out)
    assert forest.n_trees == 2 and forest.depth() <= 6
    meta = forest.meta
    assert meta["view_seeds"] == [0, 1000] and meta["views_per_tree"] and meta["n_images"] == 12
    assert meta["tpose_only"] is tpose
    assert "2 trees" in capsys.readouterr().out
    # the body forest learns its leaf offsets after fitting, the T-pose forest by default not
    assert forest.has_votes is not tpose
    if not tpose:
        assert meta["offset_views"] == 3 and 0 < meta["leaves_with_offset"] <= 1
    # --offsets-only (re)learns them for the file as it is, trees unchanged
    assert main(["train-forest", "--offsets-only", "--offset-views", "2", "-o", str(out)]) == 0
    again = load_forest(out)
    np.testing.assert_array_equal(again.nodes, forest.nodes)
    assert again.has_votes and again.meta["offset_views"] == 2
    assert "leaf offsets from 2 views" in capsys.readouterr().out
    assert main(["train-forest", "--views", "0", "-o", str(out)]) == 2
    assert main(["train-forest", "--offsets-only", "--offset-views", "0", "-o", str(out)]) == 2
