"""Builds the traceflow wheel: the extension traceflow._core and the generated protobuf
modules come from the repository's CMake (target traceflow_python, installed with
`cmake --install --component python`), the .py files from python/traceflow/.

    /usr/bin/python3 -m pip wheel --no-build-isolation --no-index --no-deps -w dist ./python

Environment: TRACEFLOW_WHEEL_BUILD_DIR (CMake build folder, default <repo>/build-wheel),
CMAKE_BUILD_PARALLEL_LEVEL (default 2), TRACEFLOW_WHEEL_CCACHE=0 to build without ccache.
Needs the Debian build dependencies of deploy/install-deps.sh; no network.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import Extension, find_packages, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
BUILD = Path(os.environ.get("TRACEFLOW_WHEEL_BUILD_DIR", REPO / "build-wheel")).resolve()
# setuptools' own scratch (build/, *.egg-info) goes there too, not into the source tree.
(BUILD / "setuptools").mkdir(parents=True, exist_ok=True)


class CMakeBuild(build_ext):
    def build_extension(self, ext):
        if not (REPO / "CMakeLists.txt").exists() or not (REPO / "guidance" / "sidecar").is_dir():
            raise RuntimeError(f"{REPO} is not the TraceFlow repository (build the wheel from ./python in it)")
        build = BUILD
        stage = build / "wheel-stage"
        args = [f"-DPython_EXECUTABLE={sys.executable}", f"-DTRACEFLOW_PYTHON3={sys.executable}",
                "-DCMAKE_BUILD_TYPE=Release", "-DTRACEFLOW_BUILD_PYTHON=ON", "-DTRACEFLOW_SANITIZE=OFF",
                "-DTRACEFLOW_BUILD_TESTS=OFF", "-DTRACEFLOW_BUILD_BENCH=OFF"]
        if os.environ.get("TRACEFLOW_WHEEL_CCACHE", "1") != "0" and shutil.which("ccache"):
            args += ["-DCMAKE_CXX_COMPILER_LAUNCHER=ccache", "-DCMAKE_C_COMPILER_LAUNCHER=ccache"]
        env = dict(os.environ)
        env.setdefault("CMAKE_BUILD_PARALLEL_LEVEL", "2")
        subprocess.run(["cmake", "-S", str(REPO), "-B", str(build), *args], check=True, env=env)
        subprocess.run(["cmake", "--build", str(build), "--target", "traceflow_python"], check=True, env=env)
        if stage.exists():
            shutil.rmtree(stage)
        subprocess.run(["cmake", "--install", str(build), "--component", "python", "--prefix", str(stage)],
                       check=True, env=env)
        # The extension where setuptools expects it; the _pb2 modules next to the package.
        target = Path(self.get_ext_fullpath(ext.name))
        target.parent.mkdir(parents=True, exist_ok=True)
        built = sorted((stage / "traceflow").glob("_core*.so"))
        if len(built) != 1:
            raise RuntimeError(f"expected one traceflow/_core*.so under {stage}, found {built}")
        shutil.copy2(built[0], target)
        v1 = target.parent / "v1"
        v1.mkdir(exist_ok=True)
        for f in (stage / "traceflow" / "v1").glob("*.py"):
            shutil.copy2(f, v1 / f.name)


setup(
    name="traceflow",
    version="0.1.0",
    description="TraceFlow: success/failure guidance for frozen flow-matching policies (Python package)",
    python_requires=">=3.9",
    packages=find_packages(where=str(HERE), include=["traceflow", "traceflow.*"]),
    package_dir={"": "."},
    ext_modules=[Extension("traceflow._core", sources=[])],
    cmdclass={"build_ext": CMakeBuild},
    install_requires=["numpy", "protobuf"],
    extras_require={"torch": ["torch"], "serve": ["websockets", "msgpack"]},
    zip_safe=False,
    options={"build": {"build_base": str(BUILD / "setuptools" / "build")},
             "egg_info": {"egg_base": str(BUILD / "setuptools")}},
)
