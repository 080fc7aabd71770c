"""The Hydra config tree lives in ``conf/`` at the top of the repository and ships inside the wheel as the
package ``moedrive.conf``; that mapping is the only thing pyproject.toml cannot express on its own."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["moedrive", "moedrive.*"]) + ["moedrive.conf"],
    package_dir={"moedrive.conf": "conf"},
)
