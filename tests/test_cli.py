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
