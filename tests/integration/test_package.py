"""The installed package: one namespace (``lumenpose.*``), a version, its entry points."""

import subprocess
import sys
from pathlib import Path

import lumenpose

ROOT = Path(__file__).resolve().parents[2]

_IMPORT_ALL = """
import importlib, pkgutil, sys
import lumenpose
names = []
for sub in ("sensors", "fusion", "transport"):
    pkg = importlib.import_module(f"lumenpose.{sub}")
    names += [pkg.__name__]
    names += [m.name for m in pkgutil.walk_packages(pkg.__path__, f"lumenpose.{sub}.")]
for name in names:
    importlib.import_module(name)
bare = sorted(m for m in sys.modules if m.split(".")[0] in ("sensors", "fusion", "transport"))
print(" ".join(names))
print(" ".join(bare))
"""


def test_every_module_imports_under_lumenpose_and_no_bare_top_level_name_is_loaded(tmp_path):
    out = subprocess.run(
        [sys.executable, "-c", _IMPORT_ALL],
        cwd=tmp_path,  # not the checkout: its folders must not be found as top-level names
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout.split("\n")
    imported, bare = set(out[0].split()), out[1].strip()
    on_disk = {
        "lumenpose." + ".".join(p.relative_to(ROOT).with_suffix("").parts).replace(".__init__", "")
        for sub in ("sensors", "fusion", "transport")
        for p in (ROOT / sub).rglob("*.py")
    }
    assert imported == on_disk  # every module file was found, and imported
    assert bare == ""


def test_every_folder_with_python_files_is_a_package():
    """setup.py finds sub-packages by their ``__init__.py``: a folder without one would
    be left out of the wheel."""
    for sub in ("sensors", "fusion", "transport"):
        for p in (ROOT / sub).rglob("*.py"):
            assert (p.parent / "__init__.py").exists(), p


def test_version_and_entry_points():
    assert lumenpose.__version__.count(".") == 2
    assert lumenpose.EkfEstimator.__module__ == "lumenpose.fusion.ekf"
    assert set(lumenpose.__all__) <= set(dir(lumenpose))
    out = subprocess.run(
        [sys.executable, "-m", "lumenpose", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert out.stdout.strip() == f"lumenpose {lumenpose.__version__}"
