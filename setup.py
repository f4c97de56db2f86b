"""The one thing pyproject.toml cannot say: the top-level ``pipelines/`` folder (the one place
pipelines are written) ships inside the package as ``mfsgen/pipelines``, so a non-editable
install finds them too (``mfsgen.runner.pipeline.pipelines_dir``). ``mfsgen/depth/data`` (the zoo and
the built-in model) is named as a package of data files: found by no ``find_packages`` (it has no
``__init__.py``), setuptools would otherwise warn that it may be left out."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["mfsgen*"]), "mfsgen.pipelines", "mfsgen.depth.data"],
    package_dir={"mfsgen.pipelines": "pipelines"},
    package_data={"mfsgen.pipelines": ["*.yaml"], "mfsgen.depth.data": ["*.onnx", "*.yaml"]},
)
