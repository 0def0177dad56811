"""`import capa` registers capa's environments as Gymnasium's convention asks (issue 32), in
either import order, without `capa`'s command line importing Gymnasium."""

import subprocess
import sys


def _run(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_import_capa_then_make_either_environment():
    out = _run(
        "import capa, gymnasium\n"
        "env = gymnasium.make('capa/CartPoleABA-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "vec = gymnasium.make_vec('capa/CartPoleABA-v0', num_envs=3, vectorization_mode='vector_entry_point')\n"
        "print(obs.shape, type(vec.unwrapped).__name__, vec.reset(seed=0)[0].shape,"
        " gymnasium.spec('capa/HRITaskSelect-v0').entry_point)"
    )
    assert out == "(4,) CartPoleABAVector (3, 4) capa.rl.taskset.training:make_env"


def test_gymnasium_imported_first_and_the_command_line_without_it():
    assert _run("import gymnasium, capa; print(gymnasium.spec('capa/CartPoleABA-v0').id)") == "capa/CartPoleABA-v0"
    assert _run("import sys, capa.cli; print('gymnasium' in sys.modules)") == "False"
