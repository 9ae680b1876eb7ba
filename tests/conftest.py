import importlib.util
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import net  # noqa: E402,F401 - the fixture

ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str):
    """Import a script from examples/ or benchmarks/ as a module (they are not packages)."""
    path = ROOT / relpath
    name = "script_" + path.stem
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def script():
    return load_script
