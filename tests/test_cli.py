import subprocess
import sys

from orchestrator.cli import main


def test_help_lists_usage(capsys):
    assert main([]) == 0
    assert "bone-cosim" in capsys.readouterr().out


def test_console_script_help_works():
    out = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0
    assert "usage: bone-cosim" in out.stdout
