"""Installs the repository's top-level folders as one namespace: ``sensors/`` ->
``lumenpose.sensors`` and so on (everything else is in ``pyproject.toml``). Every
sub-package is found by ``find_packages``, so none is ever left out of the wheel."""

from setuptools import find_packages, setup

FOLDERS = ("sensors", "fusion", "transport")

package_dir = {"lumenpose": "lumenpose"}
packages = ["lumenpose"]
for folder in FOLDERS:
    package_dir[f"lumenpose.{folder}"] = folder
    packages += [f"lumenpose.{folder}"] + [f"lumenpose.{folder}.{p}" for p in find_packages(folder)]

setup(package_dir=package_dir, packages=packages)
