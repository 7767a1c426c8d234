"""ament_python package: `colcon build` installs the executables to lib/threedoi_ros/."""

import platform
from glob import glob
from subprocess import CalledProcessError

from setuptools import find_packages, setup
from setuptools.errors import CCompilerError, CompileError, ExecError, LinkError

PACKAGE = "threedoi_ros"


def attention_kernels() -> dict:
    """The package's attention kernels (threedoi_ros/network/attention/csrc) as torch C++ extensions,
    on x86_64 Linux where torch is importable at build time: one on AMX tiles, one on AVX-512-BF16
    dot products. Elsewhere, or where one fails to compile, the encoder uses torch's own fused
    attention (`threedoi_ros.network.attention.cpu_kernels` says which runs and why)."""
    if platform.system() != "Linux" or platform.machine() != "x86_64":
        return {}
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError:
        print("setup.py: torch is not importable, so the attention kernels are not built")
        return {}
    # Both files are AVX-512 throughout; the package loads each only where the CPU has what it uses.
    flags = ["-O3", "-fopenmp", "-Wno-unknown-pragmas", "-DCPU_CAPABILITY_AVX512", "-DCPU_CAPABILITY=AVX512"]
    flags += ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mavx512bf16", "-mfma"]

    class OptionalKernels(BuildExtension.with_options(use_ninja=False)):
        """A kernel that cannot be built (a compiler too old for AMX intrinsics, say) is left out
        rather than failing the install; `threedoi bench` and the node's log then say which
        attention runs."""

        def build_extension(self, ext):
            try:
                super().build_extension(ext)
            except (CCompilerError, CompileError, ExecError, LinkError, CalledProcessError, OSError) as error:
                print(f"setup.py: {ext.name} was not built ({error}); the encoder will use another attention")

    csrc = f"{PACKAGE}/network/attention/csrc"
    kernels = [
        CppExtension(
            f"{PACKAGE}.network.attention.csrc.{name}",
            [f"{csrc}/{source}"],
            depends=[f"{csrc}/biased_attention.h"],
            extra_compile_args=flags + extra,
            extra_link_args=["-fopenmp"],
        )
        for name, source, extra in (
            ("_biased_attention", "biased_attention.cpp", ["-mamx-tile", "-mamx-bf16"]),
            ("_biased_attention_avx512", "biased_attention_avx512.cpp", []),
        )
    ]
    return {"ext_modules": kernels, "cmdclass": {"build_ext": OptionalKernels}}


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*", "nodes", "nodes.*", "bags", "bags.*"]
    ),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        # `threedoi bag demo`'s shipped data (the test photos and their hand-made annotations).
        (f"share/{PACKAGE}/demo", ["test/data/annotations.json"]),
        (f"share/{PACKAGE}/demo/images", sorted(glob("test/data/images/*"))),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    **attention_kernels(),
    maintainer="threedoi_ros developers",
    maintainer_email="threedoi-ros@example.com",
    description="3DOI (Qian & Fouhey, ICCV 2023) for ROS 2: what can a robot do at this pixel?",
    license="MIT",
    entry_points={
        "console_scripts": [
            "threedoi = threedoi_ros.cli:main",
            "interaction_node = nodes.interaction_node:main",
        ],
        # `threedoi bag ...`: the harness registers its own subcommand, so the core never imports it.
        "threedoi_ros.commands": ["bag = bags.command:register"],
    },
)
