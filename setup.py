"""ament_python package: `colcon build` installs the executables to lib/threedoi_ros/."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "threedoi_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*", "nodes", "nodes.*", "bags", "bags.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        # `threedoi bag demo`'s shipped data (the test photos and their hand-made annotations).
        (f"share/{PACKAGE}/demo", ["test/data/annotations.json"]),
        (f"share/{PACKAGE}/demo/images", sorted(glob("test/data/images/*"))),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="threedoi_ros developers",
    maintainer_email="threedoi-ros@example.com",
    description="3DOI (Qian & Fouhey, ICCV 2023) for ROS 2: what can a robot do at this pixel?",
    license="MIT",
    entry_points={
        "console_scripts": [
            "threedoi = threedoi_ros.cli:main",
            "interaction_node = nodes.interaction_node:main",
        ],
    },
)
