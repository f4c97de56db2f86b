"""The one thing pyproject.toml cannot say: the top-level ``pipelines/`` folder (the one place
pipelines are written) ships inside the package as ``mfsgen/pipelines``, so a non-editable
install finds them too (``mfsgen.runner.pipeline.pipelines_dir``)."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["mfsgen*"]), "mfsgen.pipelines"],
    package_dir={"mfsgen.pipelines": "pipelines"},
    package_data={"mfsgen.pipelines": ["*.yaml"], "mfsgen.depth": ["data/*.onnx", "data/*.yaml"]},
)
