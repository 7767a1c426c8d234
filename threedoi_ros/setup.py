"""ament_python package: `colcon build` installs the executables to lib/threedoi_ros/."""

import platform
from glob import glob
from subprocess import CalledProcessError

from setuptools import find_packages, setup
from setuptools.errors import CCompilerError, CompileError, ExecError, LinkError

PACKAGE = "threedoi_ros"


def attention_kernel() -> dict:
    """The AMX attention kernel (threedoi_ros/network/attention/csrc) as a torch C++ extension, on x86_64
    Linux where torch is importable at build time; elsewhere the package is pure Python and the
    encoder uses torch's own fused attention (`threedoi_ros.network.attention.amx` says which)."""
    if platform.system() != "Linux" or platform.machine() != "x86_64":
        return {}
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError:
        print("setup.py: torch is not importable, so the AMX attention kernel is not built")
        return {}
    # The whole file is AVX-512; the package loads it only where the CPU has AVX-512 and AMX.
    flags = ["-O3", "-fopenmp", "-Wno-unknown-pragmas", "-DCPU_CAPABILITY_AVX512", "-DCPU_CAPABILITY=AVX512"]
    flags += [
        "-mavx512f",
        "-mavx512bw",
        "-mavx512vl",
        "-mavx512dq",
        "-mavx512bf16",
        "-mfma",
        "-mamx-tile",
        "-mamx-bf16",
    ]

    class OptionalKernel(BuildExtension.with_options(use_ninja=False)):
        """A compiler that cannot build the kernel (too old for AMX intrinsics, say) leaves the
        package pure Python rather than failing the install; `threedoi bench` and the node's
        log then say which attention runs."""

        def run(self):
            try:
                super().run()
            except (CCompilerError, CompileError, ExecError, LinkError, CalledProcessError, OSError) as error:
                print(
                    f"setup.py: the AMX attention kernel was not built ({error}); "
                    "the encoder will use torch's fused attention"
                )

    kernel = CppExtension(
        f"{PACKAGE}.network.attention.csrc._biased_attention",
        [f"{PACKAGE}/network/attention/csrc/biased_attention.cpp"],
        extra_compile_args=flags,
        extra_link_args=["-fopenmp"],
    )
    return {"ext_modules": [kernel], "cmdclass": {"build_ext": OptionalKernel}}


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
    **attention_kernel(),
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
