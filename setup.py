"""The Hydra config tree lives in ``conf/`` at the top of the repository and ships inside the wheel as the
package ``moedrive.conf``; that mapping is the only thing pyproject.toml cannot express on its own. Each folder
of the tree (``conf/model/router`` ...) is listed as a (namespace) package of its own, so that setuptools ships
its YAML files as package data without a "package would be ignored" warning."""

from setuptools import find_namespace_packages, find_packages, setup

CONF_PACKAGES = [
    f"moedrive.conf.{name}" for name in find_namespace_packages(where="conf", exclude=["*__pycache__*"])
]

setup(
    packages=find_packages(include=["moedrive", "moedrive.*"]) + ["moedrive.conf", *CONF_PACKAGES],
    package_dir={"moedrive.conf": "conf"},
    package_data={package: ["*.yaml"] for package in CONF_PACKAGES},
)
