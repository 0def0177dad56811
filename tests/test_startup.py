"""`capa` answers without loading what only some commands need (torch, OpenCV, alembic...)."""

import json
import subprocess
import sys

HEAVY = ["alembic", "cv2", "gymnasium", "matplotlib", "numba", "scenedetect", "torch"]

PROBE = """
import json, sys
from typer.testing import CliRunner
import capa.cli
after_import = sorted(m for m in {heavy} if m in sys.modules)
result = CliRunner().invoke(capa.cli.app, {args})
after_command = sorted(m for m in {heavy} if m in sys.modules)
print(json.dumps([after_import, after_command, result.exit_code]))
"""


def _loaded(args: list[str]) -> list:
    code = PROBE.format(heavy=HEAVY, args=args)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_importing_the_cli_and_asking_for_help_loads_no_heavy_module():
    assert _loaded(["--help"]) == [[], [], 0]
    assert _loaded(["abatest", "--help"]) == [[], [], 0]


def test_an_argument_error_loads_no_heavy_module():
    after_import, after_command, code = _loaded(["abatest", "--trials", "nan"])
    assert (after_import, after_command) == ([], []) and code == 2
