from setuptools import find_packages, setup

package_name = "packcool_controller"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="packcool developers",
    maintainer_email="dev@packcool.org",
    description="Pack-cooling policies, evaluation and the controller node.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["packcool-controller = packcool_controller.controller_node:main"]},
)
