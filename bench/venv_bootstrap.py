"""Shared start-up of the side-by-side benchmark scripts in this folder.

Each script runs under the system Python first; `ensure_venv` then creates a virtual
environment (default `bench/.venv`, git-ignored), installs the packages the script needs with
pip, and re-executes the script with the environment's interpreter. Later runs find the
packages installed and skip pip.
"""

import os
import subprocess
import sys
import venv
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_VENV = HERE / ".venv"


def venv_python(root: Path) -> Path:
    return root / "bin" / "python"


def running_in(root: Path) -> bool:
    return Path(sys.prefix).resolve() == root.resolve()


def missing_modules(python: Path, modules):
    """Module names that `python` cannot import."""
    missing = []
    for m in modules:
        r = subprocess.run([str(python), "-c", f"import {m}"], capture_output=True)
        if r.returncode != 0:
            missing.append(m)
    return missing


def pip_install(python: Path, args):
    cmd = [str(python), "-m", "pip", "install", "--quiet", *args]
    print("+", " ".join(cmd), flush=True)
    return subprocess.run(cmd).returncode == 0


def ensure_venv(root: Path, requirements):
    """Make sure `root` holds a venv in which every module of `requirements` imports, then
    continue inside it (re-exec) if we are not there already.

    `requirements` is a list of (module, [pip-install attempts]); each attempt is a list of
    pip arguments, tried in order until one succeeds (e.g. a CPU-only index first, then
    plain PyPI).
    """
    root = Path(root)
    python = venv_python(root)
    if not python.exists():
        print(f"creating virtual environment {root}", flush=True)
        venv.EnvBuilder(with_pip=True).create(root)
    for module, attempts in requirements:
        if not missing_modules(python, [module]):
            continue
        if not any(pip_install(python, a) for a in attempts):
            sys.exit(f"could not install the package providing `{module}` into {root}")
        if missing_modules(python, [module]):
            sys.exit(f"`{module}` still does not import in {root}")
    if not running_in(root):
        os.execv(str(python), [str(python), *sys.argv])
