from setuptools import find_packages, setup

package_name = "packcool_bag"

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
    description="MCAP recorder node, bag tools and the Foxglove live view.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["packcool-bag = packcool_bag.cli:main",
                                      "packcool-recorder = packcool_bag.recorder_node:main",
                                      "packcool-live = packcool_bag.live_node:main",
                                      "packcool-identify = packcool_bag.identify:main"]},
)
