"""Packaging hook: the repository's config/ and dbc/ go into the wheel as hil/_data/, where hil.resources finds them.

They stay at the top of the repository (the layout the design card gives); an editable install reads them
there, a wheel (``pip install .``) carries a copy. Everything else is in pyproject.toml.
"""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

DATA_DIRS = ("config", "dbc")


class BuildPyWithData(build_py):
    """build_py, then config/ and dbc/ copied into the build's hil/_data/ (not for an editable install)."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        root = Path(__file__).resolve().parent
        for name in DATA_DIRS:
            dest = Path(self.build_lib) / "hil" / "_data" / name
            shutil.rmtree(dest, ignore_errors=True)
            shutil.copytree(root / name, dest, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))


setup(cmdclass={"build_py": BuildPyWithData})
