"""The extension builds, installs into a user extension repository, enables, disables and
re-enables with no errors; it registers without torch; the dependency installer honours
Blender's online access."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import tomllib
import zipfile

import bpy
import pytest

import addon_utils  # on sys.path once bpy is imported

from dream3dvg_testing import ROOT, addon_module, load_script

PACKAGE_DIRS = ("core", "scene", "operators", "panels")
OPERATORS = ("generate", "cancel", "export_svg", "import_ply", "export_ply", "bake_visibility",
             "install_dependencies", "download_weights")


def _registered(module_name: str) -> bool:
    return addon_utils.check(module_name)[1]


def _operators_present() -> dict:
    return {name: hasattr(bpy.types, f"DREAM3DVG_OT_{name}") for name in OPERATORS}


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    return load_script("build_extension").build(tmp_path_factory.mktemp("dist"))


def test_zip_layout_follows_manifest(built_zip):
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        manifest = tomllib.load(fh)
    assert built_zip.name == f"{manifest['id']}-{manifest['version']}.zip"
    names = set(zipfile.ZipFile(built_zip).namelist())
    assert {"blender_manifest.toml", "__init__.py"} <= names  # files at the zip root
    # Every source module of the package is shipped ...
    for top in PACKAGE_DIRS:
        for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, top)):
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
            for f in filenames:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(dirpath, f), ROOT).replace(os.sep, "/")
                    assert rel in names, f"{rel} missing from the zip"
    # ... and nothing that only serves development.
    for name in names:
        first = name.split("/")[0]
        assert first not in {"tests", "bench", "dev", ".venv", ".git", "dist", "out"}, name
        assert "__pycache__" not in name and not name.endswith((".pyc", ".blend", ".zip")), name


def test_manifest_permissions_are_justified():
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        manifest = tomllib.load(fh)
    assert manifest["blender_version_min"] == "4.2.0"
    assert set(manifest["permissions"]) == {"files", "network"}
    assert all(0 < len(why) <= 64 and why[-1].isalnum() for why in manifest["permissions"].values())


def test_install_enable_disable_reenable(built_zip, tmp_path):
    repo_dir = tmp_path / "repo"
    repo_dir.mkdir()
    repo = bpy.context.preferences.extensions.repos.new(
        name="Dream3DVG test", module="dream3dvg_test", custom_directory=str(repo_dir), source="USER")
    module_name = f"bl_ext.{repo.module}.dream3dvg"
    try:
        result = bpy.ops.extensions.package_install_files(
            filepath=str(built_zip), repo=repo.module, enable_on_install=True)
        assert result == {"FINISHED"}
        assert (repo_dir / "dream3dvg" / "blender_manifest.toml").is_file()
        assert _registered(module_name)
        assert all(_operators_present().values()), _operators_present()
        assert hasattr(bpy.types, "VIEW3D_PT_dream3dvg")
        assert "dream3dvg" in bpy.types.Scene.bl_rna.properties
        assert bpy.context.preferences.addons[module_name].preferences.device == "AUTO"
        assert bpy.context.scene.dream3dvg.style == "sketch"

        for _ in range(2):  # repeatedly
            bpy.ops.preferences.addon_disable(module=module_name)
            assert not _registered(module_name)
            assert not any(_operators_present().values())
            assert not hasattr(bpy.types, "VIEW3D_PT_dream3dvg")
            assert "dream3dvg" not in bpy.types.Scene.bl_rna.properties
            assert bpy.ops.preferences.addon_enable(module=module_name) == {"FINISHED"}
            assert all(_operators_present().values())
            assert hasattr(bpy.types, "VIEW3D_PT_dream3dvg")
    finally:
        if _registered(module_name):
            bpy.ops.preferences.addon_disable(module=module_name)
        bpy.context.preferences.extensions.repos.remove(repo)


_NO_TORCH = textwrap.dedent("""
    import sys
    for name in ("torch", "trimesh", "scipy", "plyfile", "fpsample", "embreex"):
        sys.modules[name] = None  # `import name` now raises ImportError
    sys.path.insert(0, {root!r})
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    from dev.extension_dev import DevExtension
    ext = DevExtension(repo_module="dream3dvg_notorch")
    ext.enable()
    assert hasattr(bpy.types, "DREAM3DVG_OT_generate")
    bpy.ops.mesh.primitive_monkey_add()
    try:
        bpy.ops.dream3dvg.generate()
    except RuntimeError as ex:
        print("REFUSED:", ex)
    ext.disable()
    assert not hasattr(bpy.types, "DREAM3DVG_OT_generate")
    ext.enable()
    ext.close()
    print("CLEAN")
    from dev.bpy_exit import leave
    leave(0)
""")


def _blender_python_command(code: str) -> list[str]:
    if bpy.app.binary_path:  # a real Blender: run a second one in the background
        return [bpy.app.binary_path, "-b", "--factory-startup", "--python-exit-code", "1",
                "--python-expr", code]
    return [sys.executable, "-c", code]


def test_registers_without_torch_and_says_what_is_missing():
    code = _NO_TORCH.format(root=ROOT)
    proc = subprocess.run(_blender_python_command(code), capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "CLEAN" in out, out
    refused = [line for line in out.splitlines() if line.startswith("REFUSED:")]
    assert refused and "Missing Python packages: torch" in refused[0], out
    assert "Traceback" not in out, out


def test_pins_match_requirements(addon):
    deps = addon_module(addon, "scene.packages")
    with open(os.path.join(ROOT, "requirements.txt")) as fh:
        pins = dict(line.strip().split("==") for line in fh if "==" in line)
    pins = {k.lower().replace("_", "-"): v for k, v in pins.items()}
    for group in (deps.REQUIRED, deps.OPTIONAL, deps.TEXT):
        for pip_name, version, _ in group.values():
            assert pins[pip_name.lower().replace("_", "-")] == version, pip_name


def test_pip_commands_install_into_target(addon, tmp_path):
    deps = addon_module(addon, "operators.dependencies")
    cmds = deps.pip_commands(str(tmp_path), "CPU", with_text=False, constraints="c.txt", python="py")
    assert len(cmds) == 2
    for cmd in cmds:
        assert cmd[:4] == ["py", "-m", "pip", "install"]
        assert cmd[cmd.index("--target") + 1] == str(tmp_path)
        assert cmd[cmd.index("--constraint") + 1] == "c.txt"
    assert cmds[0][cmds[0].index("--index-url") + 1] == deps.TORCH_INDEX["CPU"]
    assert "torch==2.13.0" in cmds[0] and not any(a.startswith("torch") for a in cmds[1])
    assert "trimesh==5.2.5" in cmds[1] and not any(a.startswith("diffusers") for a in cmds[1])
    with_text = deps.pip_commands(str(tmp_path), "CUDA", with_text=True, constraints="c.txt")
    assert any(a.startswith("diffusers==") for a in with_text[1])
    with pytest.raises(ValueError, match="torch variant"):
        deps.pip_commands(str(tmp_path), "ROCM", with_text=False, constraints="c.txt")


@pytest.mark.parametrize("operator", ["install_dependencies", "download_weights"])
def test_network_operators_refuse_when_offline(addon, operator):
    if bpy.app.online_access:
        pytest.skip("online access is allowed in this Blender")
    with pytest.raises(RuntimeError, match="Online access is disabled"):
        getattr(bpy.ops.dream3dvg, operator)()
    assert addon_module(addon, "operators.dependencies").TASK.state == "idle"


def test_background_task_logs_and_reports_failure(addon, tmp_path):
    deps = addon_module(addon, "operators.dependencies")
    task = deps.BackgroundTask()
    ok = [[sys.executable, "-c", "print('hello from pip')"]]
    task.start("probe", deps.run_commands(ok), str(tmp_path / "log.txt"), blocking=True)
    assert task.state == "done" and "hello from pip" in task.log
    assert "hello from pip" in (tmp_path / "log.txt").read_text()
    bad = ok + [[sys.executable, "-c", "import sys; sys.exit(3)"], [sys.executable, "-c", "print('never')"]]
    task.start("probe", deps.run_commands(bad), blocking=True)
    assert task.state == "failed" and "failed with exit code 3" in task.log and "never" not in task.log
