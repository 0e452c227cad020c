"""The package list of pyproject.toml's project: every package folder under the four roots, with ``prep/``,
``datasets/`` and ``train/`` mapped under ``visionpad.*`` (one import root; no top-level ``datasets``)."""

from setuptools import find_packages, setup

ROOTS = {"visionpad": "visionpad", "visionpad.prep": "prep", "visionpad.datasets": "datasets", "visionpad.train": "train"}
PACKAGES = [f"{name}.{sub}" if sub else name for name, folder in ROOTS.items() for sub in ["", *find_packages(folder)]
            if not (name == "visionpad" and sub.split(".")[0] in ("prep", "datasets", "train"))]

setup(packages=PACKAGES, package_dir=ROOTS)
