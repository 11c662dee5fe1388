"""The split requirements (issue 23 item 6): ``requirements.txt`` is the runtime list, what the
add-on's *Install dependencies* installs and nothing the tests alone need; ``requirements-dev.txt``
adds the test and development tools, and ``make test`` installs it. The oracle for each list
is the installed packages' own dependency metadata, not a list kept beside them."""
from __future__ import annotations

import ast
import importlib.metadata as metadata
import subprocess
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[2]
# What the test suite, the demo and the batch CLI import and the add-on never does.
DEV_TOOLS = ("pytest", "hypothesis", "bpy", "ray", "resvg_py")


def pins(name: str) -> dict[str, str]:
    """Canonical name -> version of each requirement line; every one must be pinned with ==."""
    found = {}
    for line in (ROOT / name).read_text().splitlines():
        line = line.split("#")[0].strip()
        if not line or line.startswith("-r "):
            continue
        requirement = Requirement(line)
        [spec] = requirement.specifier
        assert spec.operator == "==", f"{name}: {line} is not pinned with =="
        found[canonicalize_name(requirement.name)] = spec.version
    return found


def installer_pins() -> dict[str, str]:
    """The pins of scene/packages.py's groups (read from its source: importing it needs Blender)."""
    tree = ast.parse((ROOT / "scene" / "packages.py").read_text())
    groups = [ast.literal_eval(node.value) for node in tree.body if isinstance(node, ast.Assign)
              and node.targets[0].id in ("REQUIRED", "OPTIONAL", "TEXT")]
    assert len(groups) == 3
    return {canonicalize_name(pip): version for group in groups for pip, version, _ in group.values()}


def closure(names) -> set[str]:
    """``names`` and everything their installed metadata requires (no extras), canonical."""
    seen, todo = set(), [canonicalize_name(n) for n in names]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for line in metadata.distribution(name).requires or ():
            requirement = Requirement(line)
            if requirement.marker is None or requirement.marker.evaluate({"extra": ""}):
                todo.append(canonicalize_name(requirement.name))
    return seen


def test_the_runtime_list_is_what_the_installer_needs_and_no_test_tool():
    runtime, installer = pins("requirements.txt"), installer_pins()
    assert {name: runtime.get(name) for name in installer} == installer
    # numpy is Blender's own; everything the installer's packages pull in is pinned here
    # (setuptools, torch's, comes with every Python environment).
    needed = closure([*installer, "numpy"]) - {"setuptools"}
    assert set(runtime) == needed
    assert not {canonicalize_name(tool) for tool in DEV_TOOLS} & (set(runtime) | needed)


def test_the_dev_list_adds_the_tools_and_everything_they_need():
    text = (ROOT / "requirements-dev.txt").read_text().splitlines()
    assert "-r requirements.txt" in text
    runtime, dev = pins("requirements.txt"), pins("requirements-dev.txt")
    assert not set(runtime) & set(dev)
    assert closure(DEV_TOOLS) - set(runtime) - {"setuptools"} == set(dev)


def test_make_test_installs_the_dev_list_and_reinstalls_when_either_list_changes(tmp_path):
    def dry_run(*args):
        return subprocess.run(["make", "-n", *args, "test", f"VENV={tmp_path}"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout
    fresh = dry_run()
    assert "pip install --disable-pip-version-check -q -r requirements-dev.txt" in fresh and "pytest tests" in fresh
    (tmp_path / ".stamp").touch()  # newer than both lists: nothing to install
    assert "pip install" not in dry_run()
    for changed in ("requirements.txt", "requirements-dev.txt"):
        assert "-r requirements-dev.txt" in dry_run("-W", changed)
