"""The launch file, checked without the `launch` package (there is none on PyPI): parsed as Python
source, its declared arguments, remappings and parameters are compared with what the node declares
and subscribes to. That it starts the node under ROS 2 launch is not tested here (test_node.py
starts the node from install/ with the same namespace, parameters file and remappings)."""

from __future__ import annotations

import ast

import yaml

from nodes import parameters

from conftest import REPO

LAUNCH = REPO / "launch" / "interaction.launch.py"


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and getattr(n.func, "id", getattr(n.func, "attr", None)) == name
    ]


def _keywords(call: ast.Call) -> dict[str, ast.expr]:
    return {k.arg: k.value for k in call.keywords}


def _tree() -> ast.Module:
    return ast.parse(LAUNCH.read_text(encoding="utf-8"), str(LAUNCH))


def _inputs(tree: ast.Module) -> dict[str, str]:
    (assign,) = [n for n in tree.body if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", None) == "INPUTS"]
    return ast.literal_eval(assign.value)


def test_the_launch_file_defines_a_launch_description_and_is_installed():
    tree = _tree()
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    setup = (REPO / "setup.py").read_text()
    assert 'glob("launch/*.launch.py")' in setup and "share/{PACKAGE}/launch" in setup
    (node,) = _calls(tree, "Node")
    kw = _keywords(node)
    assert (ast.literal_eval(kw["package"]), ast.literal_eval(kw["executable"]), ast.literal_eval(kw["name"])) == (
        "threedoi_ros",
        "interaction_node",
        "interaction_node",
    )
    assert "interaction_node = nodes.interaction_node:main" in setup


def test_every_input_is_a_remappable_argument_and_every_argument_is_used():
    tree = _tree()
    inputs = _inputs(tree)
    declared = {ast.literal_eval(c.args[0]): _keywords(c) for c in _calls(tree, "DeclareLaunchArgument")}
    assert all("description" in kw for kw in declared.values())
    assert set(inputs) | {"image/compressed"} == set(parameters.INPUT_TOPICS)  # the compressed one follows `image`
    for name, default in inputs.items():
        assert name in declared and default == name  # by default the node's own relative names
    used = {
        ast.literal_eval(c.args[0]) for c in _calls(tree, "LaunchConfiguration") if isinstance(c.args[0], ast.Constant)
    }
    used |= set(inputs)  # remapped in a comprehension over INPUTS
    assert set(declared) <= used and {"namespace", "params_file", "image_transport"} <= set(declared)


def test_the_image_transport_argument_is_the_node_parameter():
    tree = _tree()
    declared = {ast.literal_eval(c.args[0]): _keywords(c) for c in _calls(tree, "DeclareLaunchArgument")}
    spec = {s.name: s for s in parameters.SPECS}["image_transport"]
    transport = declared["image_transport"]
    assert (
        ast.literal_eval(transport["choices"]) == list(spec.choices)
        and ast.literal_eval(transport["default_value"]) == spec.default
    )
    (node,) = _calls(tree, "Node")
    params = _keywords(node)["parameters"]
    overrides = [e for e in params.elts if isinstance(e, ast.Dict)]
    assert [ast.literal_eval(k) for d in overrides for k in d.keys] == ["image_transport"]


def test_the_default_params_file_matches_the_node_in_any_namespace():
    tree = ast.unparse(_tree())
    assert '"config", "interaction_node.yaml"' in tree.replace("'", '"')
    (key,) = yaml.safe_load((REPO / "config" / "interaction_node.yaml").read_text())
    assert key == "/**/interaction_node"
