"""Build packcool_msgs (ament_cmake + rosidl) against the ROS 2 Jazzy wheels in this venv.

Run with the venv's interpreter. It installs the generated Python package into the venv's
site-packages and the typesupport libraries into <venv>/lib, where the ros-wheels bootstrapper
already puts LD_LIBRARY_PATH, so no setup file ever needs sourcing. Idempotent: a second run
with unchanged interface files does nothing.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "packcool_msgs"
BUILD = ROOT / "build" / "packcool_msgs"
PREFIX = Path(sys.prefix)
STAMP = PREFIX / "share" / "packcool_msgs" / ".packcool_build_hash"


def interface_hash() -> str:
    """Hash of every file that defines the interfaces, so unchanged sources skip the build."""
    digest = hashlib.sha256()
    for path in sorted(SOURCE.rglob("*")):
        if path.is_file():
            digest.update(str(path.relative_to(SOURCE)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def patch_wheel_exports() -> None:
    """Point the wheels' exported Python include paths at this interpreter (they name the build host)."""
    python_include = sysconfig.get_paths()["include"]
    numpy_include = numpy.get_include()
    pattern = str(PREFIX / "share" / "*" / "cmake" / "export_*__rosidl_generator_pyExport.cmake")
    for name in glob.glob(pattern):
        path = Path(name)
        text = path.read_text()
        patched = re.sub(r"/opt/python/[^;\"]*/include/python3\.\d+", python_include, text)
        patched = re.sub(r"/opt/python/[^;\"]*/numpy/_core/include", numpy_include, patched)
        if patched != text:
            path.write_text(patched)


def build_environment() -> dict[str, str]:
    """Environment that lets CMake find ament packages and load the wheels' shared libraries."""
    site = Path(sysconfig.get_paths()["purelib"])
    library_dirs = [str(PREFIX / "lib")] + sorted(str(p) for p in site.glob("ros_*.libs"))
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = str(PREFIX)
    env["CMAKE_PREFIX_PATH"] = str(PREFIX)
    env["LD_LIBRARY_PATH"] = os.pathsep.join(library_dirs + [env.get("LD_LIBRARY_PATH", "")]).rstrip(os.pathsep)
    env["PATH"] = os.pathsep.join([str(PREFIX / "bin"), env.get("PATH", "")])
    env["PYTHONPATH"] = str(site)
    return env


def run(command: list[str], env: dict[str, str]) -> None:
    print("+", " ".join(command), flush=True)
    result = subprocess.run(command, env=env)
    if result.returncode != 0:
        sys.exit(f"build_msgs: command failed with exit code {result.returncode}: {' '.join(command)}")


def main() -> None:
    wanted = interface_hash()
    if STAMP.exists() and STAMP.read_text() == wanted and "--force" not in sys.argv:
        print("packcool_msgs is up to date")
        return
    patch_wheel_exports()
    env = build_environment()
    BUILD.mkdir(parents=True, exist_ok=True)
    run([
        "cmake", "-S", str(SOURCE), "-B", str(BUILD),
        f"-DCMAKE_INSTALL_PREFIX={PREFIX}",
        f"-DPython3_EXECUTABLE={sys.executable}",
        "-DBUILD_TESTING=OFF",
        "-DCMAKE_BUILD_TYPE=Release",
    ], env)
    run(["cmake", "--build", str(BUILD), "--parallel", str(os.cpu_count() or 2)], env)
    run(["cmake", "--install", str(BUILD)], env)
    STAMP.parent.mkdir(parents=True, exist_ok=True)
    STAMP.write_text(wanted)
    print("packcool_msgs built and installed into", PREFIX)


if __name__ == "__main__":
    main()
