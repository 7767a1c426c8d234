"""package.xml against the code: every package the installed Python imports is declared (as its
ROS package or rosdep key), or listed as pip-only; the LICENSE file is the declared licence."""

from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ET

from conftest import REPO

CODE = ("threedoi_ros", "nodes", "msg_adapters", "bags", "launch")
OWN = {"threedoi_ros", "nodes", "msg_adapters", "bags"}
ROSDEP_KEYS = {
    "cv2": "python3-opencv",
    "yaml": "python3-yaml",
    "torch": "python3-torch",
    "numpy": "python3-numpy",
    "matplotlib": "python3-matplotlib",
    "pycocotools": "python3-pycocotools",
}
PIP_ONLY = {"safetensors", "rosbags", "mcap"}  # no rosdep keys: requirements.txt (the comment in package.xml says so)


def _imports() -> set[str]:
    names: set[str] = set()
    for folder in CODE:
        for path in (REPO / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names.add(node.module.split(".")[0])
    return names - OWN - set(sys.stdlib_module_names) - {"__future__"}


def test_package_xml_declares_every_import():
    package = ET.parse(REPO / "package.xml").getroot()
    declared = {e.text for e in package if e.tag in ("exec_depend", "depend")}
    for name in sorted(_imports()):
        if name in PIP_ONLY:
            assert name in (REPO / "package.xml").read_text(), name
            continue
        assert ROSDEP_KEYS.get(name, name) in declared, name


def test_the_licence_file_is_the_declared_one():
    for package in (REPO / "package.xml", REPO.parent / "threedoi_msgs" / "package.xml"):
        assert ET.parse(package).getroot().findtext("license") == "MIT", package
    assert (REPO.parent / "LICENSE").read_text().startswith("MIT License\n")
